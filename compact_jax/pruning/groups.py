"""Group discovery: ``find_groups`` (DepGraph, Fang et al., CVPR 2023; COM-PACT, Sec. "Component-Aware Pruning
Groups").

Each connected component of the traced dependency graph that touches a parameter, is used by the computation and
is not fixed is one removable *unit*. Units whose components touch exactly the same axes form a *group*: the
hidden units of one layer, the channels of a convolution (with the stride map into the dense layer after a
flatten), or the latent shared by an encoder, a dynamics model and every head that reads the latent. A group
needs at least two units, since one always stays.

The group's members are the parameter axes it touches; its units are numbered in the order of its *root* member
(the first contraction output axis met in the trace, e.g. the producing layer's output features), and it is named
after its producing modules (``"pi/Dense_1"``; ``"encoder/Dense_0+dynamics/Dense_2"`` for a latent). Each member
leaf belongs to a component (its top-level module by default): a group in one component is component-specific,
one spanning several is a coupling group (COM-PACT, Table 2).
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter, defaultdict

import jax
import numpy as np

from compact_jax.pruning.importance import rank
from compact_jax.pruning.paths import ComponentSpec, leaf_components, leaf_paths
from compact_jax.pruning.trace import trace
from compact_jax.pruning.types import COMPONENT, COUPLING, Group, GroupMember, GroupSet


def find_groups(fn, params, *example_args, components: ComponentSpec = None) -> GroupSet:
    """The prunable groups of ``params`` as used by ``fn(params, *example_args)``, ranked by group L2 norm.

    ``fn``: any function of the params pytree traceable by ``jax.make_jaxpr``; its other arguments and all its
    outputs are fixed (not prunable). ``components``: how parameter paths map to components (see
    ``paths.leaf_components``; default: the top-level module name). A primitive without a dependency rule raises
    ``NotImplementedError`` naming it.
    """
    paths = leaf_paths(params)
    comps = leaf_components(paths, components)
    shapes = [tuple(int(n) for n in np.shape(x)) for x in jax.tree_util.tree_leaves(params)]
    t = trace(fn, params, *example_args)
    graph, labels, fixed = t.graph, t.resolution.labels, t.resolution.fixed
    n_labels = fixed.size

    is_param = np.zeros(graph.n_nodes, bool)
    for dims in t.param_dims:
        for ax in dims:
            is_param[ax] = True
    has_param = np.bincount(labels[is_param], minlength=n_labels) > 0
    has_other = np.bincount(labels[~is_param], minlength=n_labels) > 0
    unit = has_param & has_other & ~fixed

    # units touching the same axes form one group
    nodes = np.flatnonzero(unit[labels])
    pairs = np.unique(np.stack([labels[nodes], graph.axis_ids()[nodes]], axis=1), axis=0)
    by_signature: dict[tuple[int, ...], list[int]] = defaultdict(list)
    for chunk in np.split(pairs, np.flatnonzero(np.diff(pairs[:, 0])) + 1):
        if chunk.size:
            by_signature[tuple(chunk[:, 1])].append(int(chunk[0, 0]))
    unit_sets = [labs for labs in by_signature.values() if len(labs) >= 2]
    group_of_label = np.full(n_labels, -1)
    for gid, labs in enumerate(unit_sets):
        group_of_label[labs] = gid

    # the parameter axes of each group
    members: dict[int, list[tuple[int, int, np.ndarray, np.ndarray]]] = defaultdict(list)
    times = graph.producer_times()
    for leaf, dims in enumerate(t.param_dims):
        for axis, ax in enumerate(dims):
            labs = labels[ax]
            gids = group_of_label[labs]
            for gid in np.unique(gids[gids >= 0]):
                inside = gids == gid
                members[int(gid)].append((leaf, axis, np.where(inside, labs, -1), times[ax][inside]))

    raw = [_build(members[gid], paths, comps, shapes, n_labels) for gid in range(len(unit_sets))]
    raw.sort(key=lambda item: item[0])
    groups = _dedupe_names([g for _, g in raw])
    unranked = GroupSet(groups=tuple(groups), leaf_paths=tuple(paths), leaf_shapes=tuple(shapes))
    return rank(unranked, params, "l2")


def _build(mems, paths, comps, shapes, n_labels) -> tuple[tuple, Group]:
    """One group from its members ``(leaf, axis, label per index or -1, producer times of its indices)``."""
    first_time = [float(tm.min()) if tm.size else math.inf for *_, tm in mems]
    root = int(np.argmin(first_time)) if np.isfinite(min(first_time)) else 0
    root_labels = mems[root][2]
    present = root_labels >= 0
    order = np.unique(root_labels[present], return_index=True)
    labels_in_order = order[0][np.argsort(order[1])]
    unit_of_label = np.full(n_labels, -1)
    unit_of_label[labels_in_order] = np.arange(labels_in_order.size)

    group_members = []
    for (leaf, axis, labs, _), tm in zip(mems, first_time):
        uoi = np.where(labs >= 0, unit_of_label[np.maximum(labs, 0)], -1)
        group_members.append(GroupMember(paths[leaf], axis, tuple(int(u) for u in uoi), bool(np.isfinite(tm))))
    producers = sorted((tm, m.module) for m, tm in zip(group_members, first_time) if np.isfinite(tm))
    modules = list(dict.fromkeys(mod for _, mod in producers)) or [group_members[root].module]
    components = tuple(sorted({comps[leaf] for leaf, *_ in mems}))
    group = Group(
        name="+".join(modules),
        kind=COUPLING if len(components) > 1 else COMPONENT,
        components=components,
        members=tuple(group_members),
        n_units=int(labels_in_order.size),
        rank=tuple(range(labels_in_order.size)),
        params=_vanishing_params(group_members, paths, shapes),
    )
    sort_key = (first_time[root], mems[root][0], mems[root][1])
    return sort_key, group


def _vanishing_params(members: list[GroupMember], paths, shapes) -> int:
    """Parameters removed when every unit of the group goes (overlaps inside one leaf counted once)."""
    removed_per_axis: dict[str, dict[int, int]] = defaultdict(dict)
    for m in members:
        removed_per_axis[m.path][m.axis] = sum(u >= 0 for u in m.unit_of_index)
    total = 0
    for path, removed in removed_per_axis.items():
        shape = shapes[paths.index(path)]
        total += math.prod(shape) - math.prod(n - removed.get(a, 0) for a, n in enumerate(shape))
    return total


def _dedupe_names(groups: list[Group]) -> list[Group]:
    """Suffix ``#1``, ``#2``, ... to groups sharing a name (one layer whose outputs are sliced apart)."""
    counts = Counter(g.name for g in groups)
    seen: Counter = Counter()
    out = []
    for g in groups:
        if counts[g.name] > 1:
            seen[g.name] += 1
            g = dataclasses.replace(g, name=f"{g.name}#{seen[g.name]}")
        out.append(g)
    return out
