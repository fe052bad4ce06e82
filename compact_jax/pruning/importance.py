"""Unit importance inside each group, computed once from the dense parameters (DepGraph, Fang et al., CVPR 2023,
Sec. 3.3: group-level importance).

A unit's score sums, over every member of its group, the values of the weights belonging to it — producer
filters and biases, norm scales, consumer columns:

- ``"l2"``: the group L2 norm, ``sqrt(Σ w²)`` (the default);
- ``"l1"``: ``Σ |w|``;
- ``"taylor"``: first-order Taylor, ``Σ |w · ∂L/∂w|`` with ``grads = jax.grad(loss)(params, *batch)`` on a batch.

Units are removed least important first.
"""

from __future__ import annotations

import numpy as np

from compact_jax.pruning.paths import check_params
from compact_jax.pruning.types import GroupSet

METHODS = ("l2", "l1", "taylor")


def unit_scores(groups: GroupSet, params, method: str = "l2", grads=None) -> list[np.ndarray]:
    """One array of ``n_units`` scores per group (higher = more important)."""
    if method not in METHODS:
        raise ValueError(f"unknown importance method {method!r}; choose one of {list(METHODS)}")
    weights = [np.asarray(w, np.float64) for w in check_params(groups, params)]
    if method == "taylor":
        if grads is None:
            raise ValueError("method 'taylor' needs grads = jax.grad(loss)(params, *batch)")
        values = [np.abs(w * np.asarray(g, np.float64)) for w, g in zip(weights, check_params(groups, grads))]
    elif method == "l1":
        values = [np.abs(w) for w in weights]
    else:
        values = [w * w for w in weights]
    index = {p: i for i, p in enumerate(groups.leaf_paths)}
    scores = []
    for group in groups:
        s = np.zeros(group.n_units)
        for m in group.members:
            v = values[index[m.path]]
            per_index = v.sum(axis=tuple(a for a in range(v.ndim) if a != m.axis))
            uoi = np.asarray(m.unit_of_index)
            inside = uoi >= 0
            s += np.bincount(uoi[inside], weights=per_index[inside], minlength=group.n_units)
        scores.append(np.sqrt(s) if method == "l2" else s)
    return scores


def rank(groups: GroupSet, params, method: str = "l2", grads=None) -> GroupSet:
    """``groups`` with every group's units ranked by ``method`` on ``params`` (ties keep unit order)."""
    scores = unit_scores(groups, params, method, grads)
    return groups.with_ranks([np.argsort(np.argsort(s, kind="stable"), kind="stable") for s in scores])
