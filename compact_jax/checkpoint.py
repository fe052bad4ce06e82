"""Checkpoints: one folder of named array trees plus JSON metadata, written atomically and restored with checks.

Every checkpoint the project writes — an agent, a training run, a Lyapunov function, a search, a compacted model —
is a folder

    <path>/metadata.json      {"format": KIND, "version": N, "arrays": {tree: {"a/b/c": shape}}, ...}
    <path>/<tree>/            one Orbax PyTree per named tree (``params``, ``state``, ``variables``, ...)

``save`` assembles it in a hidden temporary sibling folder and renames it into place, so a crash never leaves a
half-written checkpoint and an existing one is replaced whole. ``read_metadata`` checks the kind and version;
``restore`` checks the stored layout against the expected one (missing, unexpected or mis-shaped arrays) before
reading and, on request, that no float is NaN or infinite. A missing checkpoint raises ``FileNotFoundError``;
anything else wrong raises ``ValueError`` naming the checkpoint and the problem, which the CLIs print as one
``error: ...`` line (``experiments.cli``).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from compact_jax.io import atomic_write_json
from compact_jax.trees import path_name

METADATA = "metadata.json"


def tree_shapes(tree) -> dict[str, list[int]]:
    """``{"a/b/c": shape}`` for every array leaf of a nested dict / pytree."""
    return {path: list(np.shape(leaf)) for path, leaf in flat_leaves(tree).items()}


def flat_leaves(tree) -> dict[str, Any]:
    """``{"a/b/c": leaf}`` of a pytree (dict keys, dataclass field names and sequence indices joined by ``/``)."""
    return {path_name(path): leaf for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}


def non_finite(tree) -> list[str]:
    """Paths of the float leaves of ``tree`` holding a NaN or an infinity."""
    return [path for path, leaf in flat_leaves(tree).items()
            if np.issubdtype(np.asarray(leaf).dtype, np.floating) and not np.isfinite(leaf).all()]


def check_layout(what: str, found: dict[str, list[int]], expected: dict[str, list[int]]) -> None:
    """Raise ``ValueError`` (``"<what> do not match the architecture: ..."``) listing missing, unexpected and
    mis-shaped arrays."""
    missing = sorted(set(expected) - set(found))
    extra = sorted(set(found) - set(expected))
    wrong = sorted(k for k in set(found) & set(expected) if list(found[k]) != list(expected[k]))
    if missing or extra or wrong:
        parts = []
        if missing:
            parts.append(f"missing {missing[:5]}{' ...' if len(missing) > 5 else ''}")
        if extra:
            parts.append(f"unexpected {extra[:5]}{' ...' if len(extra) > 5 else ''}")
        if wrong:
            parts.append("shape mismatch " + ", ".join(f"{k}: {found[k]} != {expected[k]}" for k in wrong[:5]))
        raise ValueError(f"{what} do not match the architecture: " + "; ".join(parts))


def clean_stale(path: Path) -> None:
    """What a writer killed mid-``save`` left beside ``path``: half-written ``.NAME.tmp-*`` folders go; a
    ``.NAME.old-*`` (killed between its two renames) is the previous checkpoint: put back if ``path`` is gone,
    else removed. (One writer per checkpoint folder, as every run here has.)"""
    for tmp in path.parent.glob(f".{path.name}.tmp-*"):
        shutil.rmtree(tmp, ignore_errors=True)
    for old in sorted(path.parent.glob(f".{path.name}.old-*")):
        if not path.exists():
            os.replace(old, path)
        else:
            shutil.rmtree(old, ignore_errors=True)


def save(path: str | os.PathLike, metadata: dict[str, Any], trees: dict[str, Any]) -> Path:
    """Write the checkpoint folder ``path`` (replacing it): ``metadata`` (JSON; must hold ``format`` and
    ``version``) and one Orbax PyTree per entry of ``trees``. Returns the absolute path."""
    if "format" not in metadata or "version" not in metadata:
        raise ValueError("checkpoint metadata needs 'format' and 'version'")
    path = Path(path).absolute()
    path.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(path)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.tmp-"))
    try:
        checkpointer = ocp.PyTreeCheckpointer()
        for name, tree in trees.items():
            checkpointer.save(tmp / name, jax.tree.map(np.asarray, tree))
        atomic_write_json(tmp / METADATA, metadata)
        old = None
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.replace(path, old)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def read_metadata(path: str | os.PathLike, kind: str, version: int, what: str, missing: str | None = None
                  ) -> dict[str, Any]:
    """The metadata of the checkpoint folder ``path``, checked to be ``kind`` at format ``version``.

    ``what`` names the checkpoint in errors ("TD-MPC checkpoint"); ``missing`` is the message when ``path`` does not
    exist (``FileNotFoundError``; default ``"no <what> at <path>"``); anything else wrong raises ``ValueError``.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(missing or f"no {what} at {path}")
    meta_file = path / METADATA
    if not path.is_dir() or not meta_file.is_file():
        raise ValueError(f"{path} is not a {what} (a folder with {METADATA})")
    try:
        metadata = json.loads(meta_file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{what} {path} is corrupt: unreadable {METADATA} ({e})") from e
    if not isinstance(metadata, dict) or metadata.get("format") != kind:
        found = metadata.get("format") if isinstance(metadata, dict) else None
        raise ValueError(f"{path} is not a {kind} checkpoint (format {found!r})")
    if metadata.get("version") != version:
        raise ValueError(f"{what} {path} has format version {metadata.get('version')!r}; this code reads {version}")
    return metadata


def restore(path: str | os.PathLike, name: str, expected: dict[str, list[int]], *, check_finite: bool):
    """The tree ``name`` of the checkpoint ``path`` as numpy arrays, after checking its stored layout against
    ``expected`` (``tree_shapes`` of the tree the caller needs) and, with ``check_finite``, that no float in it is
    NaN or infinite (``ValueError`` otherwise)."""
    path = Path(path)
    tree_dir = (path / name).absolute()  # Orbax reads no metadata through a relative path
    if not tree_dir.is_dir():  # before Orbax, which logs warnings about a missing folder before it raises
        raise ValueError(f"checkpoint {path} is corrupt: {name}/ is missing (no such folder)")
    checkpointer = ocp.PyTreeCheckpointer()
    with _held_logs() as held:  # a damaged folder: one ValueError, not Orbax's log lines before it
        try:
            item = checkpointer.metadata(tree_dir).item_metadata
        except Exception as e:  # orbax/tensorstore raise many kinds of errors for damaged files
            raise ValueError(f"checkpoint {path} is corrupt: cannot read {name}/ ({type(e).__name__}: {e})") from e
        if item is None:
            raise ValueError(f"checkpoint {path} is corrupt: {name}/ holds no Orbax PyTree")
        tree_meta = item.tree
        found = {p: list(m.shape) for p, m in flat_leaves(tree_meta).items()}
        check_layout(f"arrays of {name}/ in {path}", found, expected)
        restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), tree_meta)
        try:
            tree = checkpointer.restore(tree_dir, args=ocp.args.PyTreeRestore(restore_args=restore_args))
        except Exception as e:
            raise ValueError(f"checkpoint {path} is corrupt: cannot restore {name}/ ({type(e).__name__}: {e})") from e
        held.release()
    if check_finite:
        bad = non_finite(tree)
        if bad:
            raise ValueError(f"checkpoint {path} is corrupt: non-finite values in {bad[:5]}")
    return tree


class _HeldLogs(logging.Filter):
    """Holds back the records of the ``absl`` logger (Orbax's); ``release`` lets them through at the end."""

    def __init__(self):
        super().__init__()
        self.records: list[logging.LogRecord] = []
        self.keep = False

    def filter(self, record: logging.LogRecord) -> bool:
        self.records.append(record)
        return False

    def release(self) -> None:
        self.keep = True


@contextlib.contextmanager
def _held_logs():
    """Orbax's log records (``absl``) during a read, held back: a read that fails raises one ``ValueError`` (the
    CLIs' one ``error:`` line) without them; one that succeeds (``release``) lets them through afterwards."""
    logger = logging.getLogger("absl")
    held = _HeldLogs()
    logger.addFilter(held)
    try:
        yield held
    finally:
        logger.removeFilter(held)
        if held.keep:
            for record in held.records:
                logger.handle(record)
