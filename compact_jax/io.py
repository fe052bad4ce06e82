"""Atomic file writes: nothing a run leaves behind is ever half-written.

Every writer goes to a temporary file in the destination folder, then ``os.replace``s it into place,
which is atomic on POSIX file systems.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        # mkstemp creates 0600; give the file the permissions a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def atomic_savez(path: str | os.PathLike, compressed: bool = False, **arrays) -> Path:
    """``numpy.savez`` (``savez_compressed`` with ``compressed``) atomically."""
    import io

    import numpy as np

    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def atomic_savefig(fig, path: str | os.PathLike, **kwargs) -> Path:
    """Save a matplotlib figure atomically (PNG unless ``format`` says otherwise)."""
    import io

    buf = io.BytesIO()
    kwargs.setdefault("format", "png")
    kwargs.setdefault("dpi", 120)
    fig.savefig(buf, **kwargs)
    return atomic_write_bytes(path, buf.getvalue())


def ensure_out_dir(path: str | os.PathLike) -> Path:
    """Create the output folder, with a clear error when the path exists and is not a folder."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(f"--out {str(path)!r} exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OSError(f"cannot create output directory {str(path)!r}: {e}") from e
    return path


def display_path(path: str | os.PathLike | None) -> str | None:
    """``path`` for results.json: relative to the working directory when inside it, else absolute."""
    if path is None:
        return None
    absolute = Path(path).absolute()
    try:
        return str(absolute.relative_to(Path.cwd()))
    except ValueError:
        return str(absolute)


class Unfinished(Exception):
    """Work stopped at its time budget with its checkpoint written; ``result`` says how far it got."""

    def __init__(self, message: str, result: dict):
        super().__init__(message)
        self.message, self.result = message, result
