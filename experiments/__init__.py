"""The experiments: the ``jaxreorient`` command line (:mod:`experiments.cli`) and what it runs, joining
the library (``jaxreorient``) to the simulated world (``sim``).

:mod:`experiments.demo` (one episode with log and filmstrip), :mod:`experiments.table1` and
:mod:`experiments.table2` (the paper's tables in simulation), :mod:`experiments.sweep` (Algorithm 1
over many start poses), :mod:`experiments.common` (what they share: the cached feature databases)
and :mod:`experiments.paper` (the paper's published numbers, in one place).

The library never imports this package.
"""
