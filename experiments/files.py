"""Where the experiments keep files (:func:`cache_dir`) and their output files: checked before a run starts (a folder where a file is wanted,
or the other way round, is one clear line) and written so that a killed run never leaves a half
file or a half-overwritten folder behind."""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

from jaxreorient._files import replace_atomically

__all__ = [
    "RunFolder",
    "cache_dir",
    "check_output_file",
    "check_output_folder",
    "write_image",
    "write_json",
    "write_text",
]


def cache_dir() -> Path:
    """Where the experiments cache what they build (databases, object cards):
    ``$JAXREORIENT_CACHE``, else ``~/.cache/jaxreorient``."""
    return Path(os.environ.get("JAXREORIENT_CACHE", Path.home() / ".cache" / "jaxreorient"))


def check_output_file(path: str | os.PathLike | None, flag: str) -> Path | None:
    """``path`` as a Path if a file can be written there (ValueError naming ``flag`` otherwise)."""
    if path is None:
        return None
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{flag} {p} is a folder; give a file path")
    if p.parent.exists() and not p.parent.is_dir():
        raise ValueError(f"{flag} {p}: {p.parent} is a file, not a folder")
    return p


def check_output_folder(path: str | os.PathLike, flag: str) -> Path:
    """``path`` as a Path if it is a folder or does not exist yet (ValueError naming ``flag`` otherwise)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ValueError(f"{flag} {p} is a file; give a folder")
    return p


def write_json(path: str | os.PathLike, payload: Any, **dump_kw) -> Path:
    """Write ``payload`` as JSON to ``path`` through a temporary file renamed into place."""
    return write_text(path, json.dumps(payload, **({"indent": 1} | dump_kw)))


def write_text(path: str | os.PathLike, text: str | bytes) -> Path:
    """Write ``text`` (or bytes) to ``path`` through a temporary file renamed into place."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    data = text if isinstance(text, bytes) else text.encode()
    return replace_atomically(path, lambda fh: fh.write(data))


def write_image(path: str | os.PathLike, rgb) -> Path:
    """Write an (H, W, 3) uint8 RGB image to ``path`` (format from its suffix, PNG when it has none
    OpenCV knows) through a temporary file renamed into place."""
    import cv2
    import numpy as np

    p = Path(path)
    ext = p.suffix.lower() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff") else ".png"
    ok, buf = cv2.imencode(ext, cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"{p}: OpenCV cannot encode the image as {ext}")
    return write_text(p, buf.tobytes())


class RunFolder:
    """A run's output folder that an earlier run's output survives: the run writes into a fresh
    temporary folder beside ``final``; :meth:`commit` puts it in place of ``final`` (whose earlier
    run, if any, is removed only then), :meth:`keep_failed` moves it beside ``final`` as
    ``<final>-failed-<time>`` and leaves ``final`` as it was. A run killed before either leaves
    ``final`` untouched (and a ``.<name>.partial-<pid>`` folder behind).

    ``final`` must be absent, empty, or hold an earlier run's files (``marker`` in it); anything
    else is refused, so a user's folder is never replaced.
    """

    def __init__(self, final: str | os.PathLike, flag: str, marker: str):
        self.final = check_output_folder(final, flag)
        self.marker = marker
        if self.final.is_dir() and any(self.final.iterdir()) and not (self.final / marker).exists():
            raise ValueError(f"{flag} {self.final} holds files that are not an earlier run's (no {marker}); "
                             f"give an empty or new folder")
        self.final.parent.mkdir(parents=True, exist_ok=True)
        self.path = self.final.parent / f".{self.final.name}.partial-{os.getpid()}"
        shutil.rmtree(self.path, ignore_errors=True)
        self.path.mkdir()

    def commit(self) -> Path:
        """Put the run in place of ``final``; returns ``final``."""
        old = self.final.parent / f".{self.final.name}.old-{os.getpid()}"
        if self.final.exists():
            os.replace(self.final, old)
        os.replace(self.path, self.final)
        shutil.rmtree(old, ignore_errors=True)
        return self.final

    def keep_failed(self) -> Path:
        """Keep the run beside ``final`` as ``<final>-failed-<time>``; returns that folder."""
        failed = self.final.parent / f"{self.final.name}-failed-{time.strftime('%Y%m%d-%H%M%S')}"
        n = 1
        while failed.exists():
            failed = failed.with_name(f"{failed.name.split('.')[0]}.{n}")
            n += 1
        os.replace(self.path, failed)
        return failed
