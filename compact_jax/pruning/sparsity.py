"""Exact sparsity: removed parameters / all parameters (COM-PACT, Table 3), and the coefficients reaching a target.

The count is the one a compacted model really loses: for each leaf, ``size - Π_axis kept(axis)``.
``removed_params`` and ``sparsity`` are jit-compatible (and vmappable) in ``c``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

import jax
import jax.numpy as jnp
import numpy as np

from compact_jax.pruning.coefficients import axis_keeps, check_coefficients
from compact_jax.pruning.paths import check_params
from compact_jax.pruning.types import Group, GroupSet


def removed_params(groups: GroupSet, c) -> jax.Array:
    """Number of parameters coefficients ``c`` remove (int32)."""
    keeps = axis_keeps(groups, check_coefficients(groups, c))
    removed = 0
    for path, shape in zip(groups.leaf_paths, groups.leaf_shapes):
        if not any((path, a) in keeps for a in range(len(shape))):
            continue
        kept = 1
        for axis, n in enumerate(shape):
            kept = kept * (keeps[(path, axis)].sum(dtype=np.int32) if (path, axis) in keeps else n)
        removed = removed + (math.prod(shape) - kept)
    return jnp.asarray(removed, jnp.int32)


def sparsity(groups: GroupSet, params, c) -> jax.Array:
    """Removed parameters / total parameters (float32), for ``params`` of the shapes ``groups`` were found for."""
    check_params(groups, params)
    return removed_params(groups, c).astype(jnp.float32) / np.float32(groups.total_params)


def coefficients_for_sparsity(
    target: float, groups: GroupSet, which: Callable[[Group], bool] | Iterable[str] | None = None
) -> np.ndarray:
    """The smallest uniform coefficient over the chosen groups (others 0) whose sparsity is at least ``target``.

    ``which``: the groups to prune — ``None`` (all), a predicate on ``Group`` (e.g. ``lambda g: g.kind ==
    "component"``, COM-PACT's choice) or group names. Raises ``ValueError`` when the target is outside [0, 1) or
    more than those groups can remove (each keeps one unit).
    """
    if not 0.0 <= target < 1.0:
        raise ValueError(f"target sparsity must be in [0, 1), got {target}")
    if which is None:
        chosen = list(range(len(groups)))
    elif callable(which):
        chosen = [i for i, g in enumerate(groups) if which(g)]
    else:
        chosen = [groups.index(name) for name in which]
    if not chosen:
        raise ValueError("no group chosen to prune")
    # sparsity under a uniform coefficient u only changes at u = k / n_units of a chosen group, and never decreases:
    # bisect for the first step that reaches the target
    steps = np.unique(np.concatenate([np.arange(groups[i].n_units) / groups[i].n_units for i in chosen]))

    def coefficients(u: float) -> np.ndarray:
        c = np.zeros(len(groups), np.float32)
        c[chosen] = u
        return c

    def reaches(u: float) -> bool:
        return int(removed_params(groups, coefficients(u))) >= target * groups.total_params

    if not reaches(steps[-1]):
        most = int(removed_params(groups, coefficients(steps[-1]))) / groups.total_params
        names = [groups.names[i] for i in chosen]
        raise ValueError(f"target sparsity {target} is out of reach: pruning {names} removes at most {most:.4f}")
    lo, hi = 0, steps.size - 1  # reaches(steps[hi]) holds
    while lo < hi:
        mid = (lo + hi) // 2
        if reaches(steps[mid]):
            hi = mid
        else:
            lo = mid + 1
    return coefficients(steps[hi])
