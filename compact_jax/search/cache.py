"""Resumable work after the search: the verdict traces of every batch, on disk, keyed by what determines them.

Selection, verification, the fallbacks, the back-off's bisection, the boundary curve and the margins run many
batches of verdict episodes (under the MPPI planner on one GPU: minutes, more than one device call holds). Each
batch is a pure function of its inputs — the problem (dense params, the base pruned, V, compensation, the controller
and its planner, the criteria, the env), the controllers of the batch (their coefficients, or their parameters),
the episode keys and the verdict's settings — so its traces are stored under the SHA-256 of those inputs, written
atomically (``compact_jax.io``). A run killed anywhere and started again with ``--resume`` replays the same calls:
every finished batch is read back, bit for bit, and the work goes on from the first one that was not finished.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from compact_jax.io import atomic_savez


def digest(*parts: Any) -> str:
    """SHA-256 of ``parts``: arrays and pytrees by dtype, shape and bytes (PRNG keys by their data), anything
    else by its sorted JSON (``repr`` where JSON has no form)."""
    h = hashlib.sha256()
    for part in parts:
        leaves = jax.tree_util.tree_leaves(part)
        if leaves and all(hasattr(x, "shape") for x in leaves):
            for x in leaves:
                if jax.dtypes.issubdtype(getattr(x, "dtype", np.float32), jax.dtypes.prng_key):
                    x = jax.random.key_data(x)
                a = np.ascontiguousarray(np.asarray(x))
                h.update(f"{a.dtype.str}{a.shape}".encode())
                h.update(a.tobytes())
        else:
            h.update(json.dumps(part, sort_keys=True, default=repr).encode())
        h.update(b"|")
    return h.hexdigest()


class TraceCache:
    """A folder of ``<digest>.npz`` files, one per finished batch; ``hits`` / ``misses`` count this run's calls."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.hits = 0
        self.misses = 0

    def get(self, key: str, compute: Callable[[], dict[str, np.ndarray]], fields: tuple[str, ...] | None = None
            ) -> dict[str, np.ndarray]:
        """The stored arrays of ``key``, or ``compute()``'s, stored before they are returned. An unreadable file
        (a disk that failed mid-write elsewhere) or one that lacks any of ``fields`` is computed again."""
        path = self.root / f"{key}.npz"
        if path.is_file():
            try:
                with np.load(path, allow_pickle=False) as f:
                    out = {k: f[k] for k in f.files}
                if fields is None or set(fields) <= set(out):
                    self.hits += 1
                    return out
            except (OSError, ValueError, zipfile.BadZipFile, EOFError):
                pass
        out = {k: np.asarray(v) for k, v in compute().items()}
        atomic_savez(path, **out)
        self.misses += 1
        return out

    def check(self, fields: tuple[str, ...], consistent: Callable[[dict[str, np.ndarray]], str | None] | None = None
              ) -> int:
        """Before any work: the folder, if there, is a folder, and every stored batch in it reads back with each of
        ``fields`` and, with ``consistent`` (``arrays -> None`` or what is wrong), consistent arrays. ``ValueError``
        naming the file otherwise (a run writes its batches atomically, so an unreadable one was damaged outside
        it: refused here, where ``get`` would run it again); returns the number of batches."""
        if not self.root.exists():
            return 0
        if not self.root.is_dir():
            raise ValueError(f"the verdict cache {str(self.root)!r} is not a folder")
        count = 0
        for path in sorted(self.root.glob("*.npz")):
            try:
                with np.load(path, allow_pickle=False) as f:
                    arrays = {k: f[k] for k in f.files}
            except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
                raise ValueError(f"the verdict batch {str(path)!r} is corrupt: unreadable ({type(e).__name__}: {e})"
                                 ) from None
            missing = [k for k in fields if k not in arrays]
            if missing:
                raise ValueError(f"the verdict batch {str(path)!r} is corrupt: it lacks {missing} (holds "
                                 f"{sorted(arrays)[:8]})")
            problem = None if consistent is None else consistent(arrays)
            if problem:
                raise ValueError(f"the verdict batch {str(path)!r} is corrupt: {problem}")
            count += 1
        return count

    def clear(self) -> None:
        """Remove every stored batch (a fresh run must not read an older run's)."""
        if self.root.is_dir():
            for f in self.root.glob("*.npz"):
                f.unlink()
            for f in self.root.glob(".*.tmp"):
                f.unlink()



def cached(cache: TraceCache | None, key_parts: tuple, compute: Callable[[], dict[str, np.ndarray]],
           fields: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    """``compute()`` through ``cache`` (``None``: no cache) under ``digest(*key_parts)``; a stored batch without
    every one of ``fields`` is computed again."""
    if cache is None:
        return {k: np.asarray(v) for k, v in compute().items()}
    return cache.get(digest(*key_parts), compute, fields)
