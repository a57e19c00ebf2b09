"""Writing a file so that it is either whole under its name or not there: through a temporary
file of this process (``.<name>.tmp-<pid>``, so two processes writing the same file, e.g. a
cached database built by both halves of a split sweep, never share one), renamed into place, and
removed when the write fails."""

from __future__ import annotations

import os
from pathlib import Path
from typing import BinaryIO, Callable


def replace_atomically(path: str | os.PathLike, write: Callable[[BinaryIO], object]) -> Path:
    """Call ``write`` on a binary file handle, then rename what it wrote onto ``path`` (in an
    existing folder); an earlier file at ``path`` stays as it was when ``write`` raises."""
    p = Path(path)
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            write(fh)
        os.replace(tmp, p)
    finally:
        tmp.unlink(missing_ok=True)
    return p
