"""Stability by physics: release candidate placements onto the table and score which ones end
standing as predicted (Algorithm 1's *Evaluate*, beyond the analytic standing-set check).

Each placement is a predicted object pose ``T_world_obj`` resting on the table (the plane z = 0)
and the index of the standing condition of ``S`` it is predicted to end in. For every placement
K release samples are drawn (:class:`ReleaseNoise`: slip about the grasp axis, a small tilt, a
release height and small velocities), each is rolled out for at most T steps, and a sample counts
as *standing as predicted* when, at rest, the expected object axis lies within the tolerance of
the world z axis. The score of a placement is the fraction of its K samples that do.

Two backends, one API and one set of semantics:

* ``"mjx"``: MuJoCo XLA, all samples in one ``lax.while_loop`` over chunks of steps that stops
  once every sample has settled (the default on a GPU/TPU).
* ``"mujoco"``: MuJoCo C ``mujoco.rollout`` on a thread pool, chunk by chunk, re-rolling only
  the samples still moving (the default on a CPU, where it is the faster one; figures in
  ``docs/benchmarks.md``).

Both backends receive the same release states (computed here in JAX), use the same solver
settings (:class:`StabilityConfig`), freeze a sample at the first chunk end at which it has been
at rest for the whole chunk (or its energy decides it, below), and label it with the same
function; only the physics differ.

The rollout model holds only the object, a free body whose frame is the object frame, and the
table as a plane at z = 0 (``sim.stability_model.stability_mjcf`` builds one for the simulated
objects). A sample's release pose is re-seated so that its lowest point sits at the sampled
release height above the table.

An analytic pre-filter decides, without simulation, samples that *cannot* end standing as
predicted: contacts only dissipate energy, so a sample whose release energy (potential plus
kinetic, as a centre-of-mass height) lies below the lowest centre-of-mass height of any resting
pose in the expected condition (minus a margin) is labelled unstable. It never labels a sample
stable; that takes physics.

The same bound decides samples *in flight* (``StabilityConfig.energy_stop``): at every chunk end a
moving sample whose energy has dropped below that height can never reach the expected condition
(:attr:`StabilityStatus.ENERGY_OUT`), and one that lies inside the expected condition's cone with
less energy than the lowest centre-of-mass height on the cone's rim can never leave it, so it ends
standing as predicted (:attr:`StabilityStatus.ENERGY_IN`). Both backends stop rolling such
samples, which spares the long tail of rocking and tumbling samples most of their steps.

One module per idea: :mod:`.types` (settings, inputs, result, :class:`StabilityStatus`),
:mod:`.model` (loading the rollout model), :mod:`.bounds` (closed-form seating and energy bounds,
the chunk-end decision), :mod:`.release` (release samples and labels), :mod:`.validate`,
:mod:`.batching`, :mod:`.mjx_backend`, :mod:`.c_backend` and :mod:`.scoring` (:func:`score`).
This package face re-exports the public API.
"""

from jaxreorient.stability.scoring import BACKENDS, default_backend, score
from jaxreorient.stability.types import (
    Placements,
    ReleaseNoise,
    StabilityConfig,
    StabilityResult,
    StabilityStatus,
)

__all__ = [
    "ReleaseNoise",
    "StabilityConfig",
    "Placements",
    "StabilityResult",
    "StabilityStatus",
    "score",
    "default_backend",
    "BACKENDS",
]
