"""Save and load a compacted model with its pruning plan (an orbax checkpoint: the params and a JSON plan).

The plan — the dense model's groups (members, index maps, rankings) and the coefficients — says exactly which
units were kept, so loading checks that every parameter has the compacted shape the plan implies.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import orbax.checkpoint as ocp

from compact_jax.pruning.compaction import compacted_shapes
from compact_jax.pruning.paths import leaf_paths
from compact_jax.pruning.types import PruningPlan

_FORMAT = "compact_jax.pruning.compacted"
_VERSION = 1


def _check_fits(params, plan: PruningPlan, where: str) -> None:
    paths = leaf_paths(params)
    if tuple(paths) != plan.groups.leaf_paths:
        missing = sorted(set(plan.groups.leaf_paths) - set(paths))
        extra = sorted(set(paths) - set(plan.groups.leaf_paths))
        raise ValueError(
            f"{where}: params do not match the plan's tree (missing {missing[:5]}, unexpected {extra[:5]})"
        )
    expected = compacted_shapes(plan.groups, plan.coefficients)
    for path, leaf, shape in zip(paths, jax.tree_util.tree_leaves(params), expected):
        if tuple(leaf.shape) != shape:
            raise ValueError(f"{where}: parameter {path!r} has shape {tuple(leaf.shape)}, the plan implies {shape}")


def save_compacted(path: str | os.PathLike, params, plan: PruningPlan) -> Path:
    """Write compacted ``params`` and their ``plan`` to the folder ``path`` (replaced if it exists)."""
    _check_fits(params, plan, "save_compacted")
    path = Path(path).resolve()
    meta = {"format": _FORMAT, "version": _VERSION, "plan": plan.to_dict()}
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckpt:
        ckpt.save(path, ocp.args.Composite(params=ocp.args.StandardSave(params), plan=ocp.args.JsonSave(meta)),
                  force=True)
    return path


def load_compacted(path: str | os.PathLike):
    """``(params, plan)`` from a folder written by ``save_compacted``, checked against each other."""
    path = Path(path).resolve()
    if not path.is_dir():
        raise FileNotFoundError(f"no compacted-model checkpoint at {str(path)!r}")
    try:
        with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckpt:
            restored = ckpt.restore(
                path, ocp.args.Composite(params=ocp.args.StandardRestore(), plan=ocp.args.JsonRestore())
            )
    except (FileNotFoundError, KeyError, ValueError) as e:
        raise ValueError(f"{str(path)!r} is not a compacted-model checkpoint: {e}") from e
    meta = restored["plan"]
    if not isinstance(meta, dict) or meta.get("format") != _FORMAT or meta.get("version") != _VERSION:
        raise ValueError(f"{str(path)!r}: plan metadata is not {_FORMAT} version {_VERSION}")
    plan = PruningPlan.from_dict(meta["plan"])
    params = restored["params"]
    _check_fits(params, plan, f"load_compacted({str(path)!r})")
    return params, plan
