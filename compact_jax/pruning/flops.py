"""Analytic FLOP count of a function of the params, dense or compacted.

XLA's ``cost_analysis`` counts a loop body once; here every equation of the jaxpr is counted, times the trip
counts of the scans around it. Convention: a contraction costs 2 FLOPs per multiply-add (``dot_general``: 2 ·
|lhs| · |rhs free axes|; convolution: 2 · |output| · |window| · input channels); every arithmetic element-wise op,
activation, comparison and reduction costs 1 per element; data movement (reshape, broadcast, concatenate, slicing,
type conversion) and random-number generation are free.

With ``groups`` and ``c``, the count is that of the compacted model: the function is traced at the dense shapes
and every axis is shrunk to the indices that stay — no compacted model needs to be built.
"""

from __future__ import annotations

import numpy as np

from compact_jax.pruning.coefficients import axis_keeps, concrete_coefficients
from compact_jax.pruning.paths import check_params
from compact_jax.pruning.trace import trace
from compact_jax.pruning.types import GroupSet


def count_flops(fn, params, *example_args, groups: GroupSet | None = None, c=None) -> int:
    """FLOPs of one call ``fn(params, *example_args)``; with ``groups`` and ``c``, of its compacted version.

    The groups may come from another function of the same params (e.g. a closed-loop rollout, and FLOPs of the
    policy alone); ``ValueError`` if ``fn`` ties a removed unit to a kept one (the groups do not fit it).
    """
    t = trace(fn, params, *example_args)
    kept_node = np.ones(t.graph.n_nodes, bool)
    if groups is not None:
        if c is None:
            raise ValueError("count_flops with groups needs the coefficients c")
        check_params(groups, params)
        keeps = axis_keeps(groups, concrete_coefficients(groups, c))
        in_group = {key: np.zeros(keep.shape, bool) for key, keep in keeps.items()}
        for g in groups:
            for m in g.members:
                in_group[(m.path, m.axis)] |= np.asarray(m.unit_of_index) >= 0
        labels = t.resolution.labels
        removed_label = np.zeros(t.resolution.fixed.size, bool)
        kept_label = np.zeros(t.resolution.fixed.size, bool)
        index = {p: i for i, p in enumerate(groups.leaf_paths)}
        for (path, axis), keep in keeps.items():
            keep = np.asarray(keep)
            nodes = t.param_dims[index[path]][axis]
            removed_label[labels[nodes[~keep]]] = True
            kept_label[labels[nodes[keep & in_group[(path, axis)]]]] = True
        if np.any(removed_label & kept_label):
            raise ValueError("these groups do not fit this function: it ties a removed unit to a kept one")
        kept_node = ~removed_label[labels]
    total = 0
    for cost in t.graph.costs:
        n = cost.multiplier * cost.coeff
        for ax in cost.axes:
            n *= int(kept_node[ax].sum())
        total += n
    return total
