"""Compaction: physically remove the pruned units (DepGraph, Fang et al., CVPR 2023, Sec. 3.1: prune a group
by slicing every member).

``compact(groups, params, c)`` keeps, along every member axis, the indices of kept units in their original order,
so concatenation offsets and flattening stride maps stay consistent; its outputs equal the masked model's (see
``masks.py``). It returns the smaller params and the new width of every module with a ``kernel`` (Flax ``Dense`` /
``Conv`` ``features``: the last axis of the kernel), which a model needs to be rebuilt at the compacted size.
``expand`` puts compacted params back at the dense shapes (zeros where units went).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from compact_jax.pruning.coefficients import axis_keeps, concrete_coefficients
from compact_jax.pruning.paths import check_params
from compact_jax.pruning.types import GroupSet


def _kept_indices(groups: GroupSet, c) -> dict[tuple[str, int], np.ndarray]:
    keeps = axis_keeps(groups, concrete_coefficients(groups, c))
    return {key: np.flatnonzero(np.asarray(keep)) for key, keep in keeps.items()}


def compacted_shapes(groups: GroupSet, c) -> tuple[tuple[int, ...], ...]:
    """The shape of every leaf (in ``groups.leaf_paths`` order) after compaction with ``c``."""
    kept = _kept_indices(groups, c)
    return tuple(
        tuple(kept[(path, a)].size if (path, a) in kept else n for a, n in enumerate(shape))
        for path, shape in zip(groups.leaf_paths, groups.leaf_shapes)
    )


def module_widths(paths, shapes) -> dict[str, int]:
    """``{module path: size of the last axis of its kernel}`` for every module with a ``kernel`` leaf."""
    return {
        path.rpartition("/")[0]: int(shape[-1])
        for path, shape in zip(paths, shapes)
        if path.rpartition("/")[2] == "kernel" and len(shape)
    }


def expand(groups: GroupSet, small, c):
    """The inverse of ``compact``: compacted params back at the dense shapes, zeros where units were removed.

    ``expand(groups, compact(groups, params, c)[0], c)`` is ``masked_params(groups, params, c)``, so a compacted
    (e.g. fine-tuned) model can be evaluated, or pruned further, next to the dense one in the dense
    parameterisation.
    """
    kept = _kept_indices(groups, c)
    leaves = jax.tree_util.tree_leaves(small)
    expected = compacted_shapes(groups, c)
    if len(leaves) != len(expected):
        raise ValueError(f"expand: {len(leaves)} leaves, the groups have {len(expected)}")
    out = []
    for path, leaf, shape, want in zip(groups.leaf_paths, leaves, groups.leaf_shapes, expected):
        x = np.asarray(leaf)
        if x.shape != want:
            raise ValueError(f"expand: parameter {path!r} has shape {x.shape}, the plan implies {want}")
        full = x
        for axis, n in enumerate(shape):
            if (path, axis) in kept and kept[(path, axis)].size != n:
                grown = np.zeros(full.shape[:axis] + (n,) + full.shape[axis + 1:], x.dtype)
                index = [slice(None)] * full.ndim
                index[axis] = kept[(path, axis)]
                grown[tuple(index)] = full
                full = grown
        out.append(jnp.asarray(full))
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(small), out)


def compact(groups: GroupSet, params, c) -> tuple[object, dict[str, int]]:
    """``(smaller params, module widths)``: ``params`` with the units removed by concrete coefficients ``c``."""
    leaves = check_params(groups, params)
    kept = _kept_indices(groups, c)
    out = []
    for path, leaf in zip(groups.leaf_paths, leaves):
        x = np.asarray(leaf)
        for axis in range(x.ndim):
            if (path, axis) in kept:
                x = np.take(x, kept[(path, axis)], axis=axis)
        out.append(jnp.asarray(x))
    small = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(params), out)
    return small, module_widths(groups.leaf_paths, [x.shape for x in out])
