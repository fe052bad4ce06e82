"""The data of structured pruning: groups, their members and a pruning plan.

A *group* (DepGraph, Fang et al., CVPR 2023, Sec. 3) is a set of parameter slices that must be removed together:
removing unit ``u`` of a group removes, in every member ``(path, axis)``, the indices ``i`` of that axis with
``unit_of_index[i] == u``. COM-PACT (Sec. "Component-Aware Pruning Groups") labels each group by the components
its members belong to: *component-specific* when they all lie in one, *coupling* when they span several.

Every class here is a frozen dataclass of tuples, registered with ``jax.tree_util.register_static``: hashable, a
pytree without leaves, so a ``GroupSet`` can be closed over or passed straight through ``jax.jit``/``jax.vmap``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Iterator

import jax

COMPONENT = "component"
COUPLING = "coupling"

_FORMAT_VERSION = 1


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class GroupMember:
    """One parameter axis taking part in a group.

    ``path``: the parameter leaf ("/"-joined keys, e.g. ``"q1/Dense_0/kernel"``); ``axis``: the axis of that leaf;
    ``unit_of_index[i]``: the group unit that index ``i`` of the axis belongs to, or -1 when it belongs to no unit
    of this group (another group's slice, or an unprunable index such as the action's row of a ``concat(z, a)``
    layer). A unit may own several indices: a flattened conv channel owns every ``(h, w)`` row of the dense layer
    that follows (the stride map). ``producer``: the axis is the output axis of a contraction (a kernel's output
    features) — the layer that computes the group's units.
    """

    path: str
    axis: int
    unit_of_index: tuple[int, ...]
    producer: bool

    @property
    def module(self) -> str:
        """The module owning the leaf: its path without the last key (``"q1/Dense_0"``)."""
        return self.path.rpartition("/")[0] or self.path

    @property
    def size(self) -> int:
        """Length of the member axis."""
        return len(self.unit_of_index)


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class Group:
    """A prunable group: ``n_units`` units removed together across ``members``.

    ``rank[u]``: position of unit ``u`` in ascending importance (0 = least important, removed first), set once from
    the dense parameters. ``params``: how many parameters vanish when every unit goes (producer filters and biases,
    norm scales, consumer columns), COM-PACT's group size.
    """

    name: str
    kind: str
    components: tuple[str, ...]
    members: tuple[GroupMember, ...]
    n_units: int
    rank: tuple[int, ...]
    params: int

    def __post_init__(self):
        if self.kind not in (COMPONENT, COUPLING):
            raise ValueError(f"group {self.name!r}: kind must be {COMPONENT!r} or {COUPLING!r}, got {self.kind!r}")
        if sorted(self.rank) != list(range(self.n_units)):
            raise ValueError(f"group {self.name!r}: rank must be a permutation of range({self.n_units})")
        for m in self.members:
            if max(m.unit_of_index) >= self.n_units or min(m.unit_of_index) < -1:
                raise ValueError(f"group {self.name!r}: member {m.path} axis {m.axis} has a unit index out of range")

    @property
    def modules(self) -> tuple[str, ...]:
        """The distinct modules of the members, in member order."""
        return tuple(dict.fromkeys(m.module for m in self.members))

    @property
    def paths(self) -> tuple[str, ...]:
        """The distinct parameter leaves of the members, in member order."""
        return tuple(dict.fromkeys(m.path for m in self.members))


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class GroupSet:
    """Every prunable group of a model, with the paths and shapes of all its parameter leaves.

    Behaves as a sequence of ``Group`` (``len``, iteration, indexing by position or by name). A coefficient vector
    ``c`` for it has one entry per group, in this order. Leaves are in ``jax.tree_util`` flattening order.
    """

    groups: tuple[Group, ...]
    leaf_paths: tuple[str, ...]
    leaf_shapes: tuple[tuple[int, ...], ...]

    def __post_init__(self):
        if len(self.leaf_paths) != len(self.leaf_shapes):
            raise ValueError("leaf_paths and leaf_shapes must have the same length")
        names = [g.name for g in self.groups]
        if len(set(names)) != len(names):
            raise ValueError(f"group names must be unique, got {names}")
        known = set(self.leaf_paths)
        for g in self.groups:
            for m in g.members:
                if m.path not in known:
                    raise ValueError(f"group {g.name!r}: member {m.path!r} is not a parameter leaf")
                shape = self.leaf_shapes[self.leaf_paths.index(m.path)]
                if not 0 <= m.axis < len(shape) or shape[m.axis] != m.size:
                    raise ValueError(f"group {g.name!r}: member {m.path} axis {m.axis} does not fit shape {shape}")

    def __len__(self) -> int:
        return len(self.groups)

    def __iter__(self) -> Iterator[Group]:
        return iter(self.groups)

    def __getitem__(self, key: int | str) -> Group:
        if isinstance(key, str):
            return self.groups[self.index(key)]
        return self.groups[key]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(g.name for g in self.groups)

    @property
    def total_params(self) -> int:
        """Number of scalars in the whole parameter tree (COM-PACT counts weights, biases and norm parameters)."""
        return sum(math.prod(s) for s in self.leaf_shapes)

    def index(self, name: str) -> int:
        """Position of the group called ``name``."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no group named {name!r}; groups are {list(self.names)}") from None

    def with_ranks(self, ranks: list[tuple[int, ...]]) -> GroupSet:
        """The same groups with new unit rankings (one permutation per group)."""
        if len(ranks) != len(self.groups):
            raise ValueError(f"need one ranking per group ({len(self.groups)}), got {len(ranks)}")
        groups = tuple(dataclasses.replace(g, rank=tuple(int(r) for r in rk)) for g, rk in zip(self.groups, ranks))
        return dataclasses.replace(self, groups=groups)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (``from_dict`` inverts it)."""
        return {
            "version": _FORMAT_VERSION,
            "leaves": [{"path": p, "shape": list(s)} for p, s in zip(self.leaf_paths, self.leaf_shapes)],
            "groups": [
                {
                    "name": g.name,
                    "kind": g.kind,
                    "components": list(g.components),
                    "n_units": g.n_units,
                    "rank": list(g.rank),
                    "params": g.params,
                    "members": [
                        {"path": m.path, "axis": m.axis, "producer": m.producer, "unit_of_index": list(m.unit_of_index)}
                        for m in g.members
                    ],
                }
                for g in self.groups
            ],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GroupSet:
        """Inverse of ``to_dict``; a malformed dict raises ``ValueError``."""
        try:
            if d["version"] != _FORMAT_VERSION:
                raise ValueError(f"unsupported group-set format version {d['version']!r} (expected {_FORMAT_VERSION})")
            groups = tuple(
                Group(
                    name=str(g["name"]),
                    kind=str(g["kind"]),
                    components=tuple(str(c) for c in g["components"]),
                    n_units=int(g["n_units"]),
                    rank=tuple(int(r) for r in g["rank"]),
                    params=int(g["params"]),
                    members=tuple(
                        GroupMember(
                            path=str(m["path"]),
                            axis=int(m["axis"]),
                            producer=bool(m["producer"]),
                            unit_of_index=tuple(int(u) for u in m["unit_of_index"]),
                        )
                        for m in g["members"]
                    ),
                )
                for g in d["groups"]
            )
            return cls(
                groups=groups,
                leaf_paths=tuple(str(leaf["path"]) for leaf in d["leaves"]),
                leaf_shapes=tuple(tuple(int(n) for n in leaf["shape"]) for leaf in d["leaves"]),
            )
        except (KeyError, TypeError) as e:
            raise ValueError(f"not a GroupSet dict: {e!r}") from e


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class PruningPlan:
    """What a compacted model was cut with: the dense model's groups and one coefficient per group."""

    groups: GroupSet
    coefficients: tuple[float, ...]

    def to_dict(self) -> dict[str, Any]:
        return {"groups": self.groups.to_dict(), "coefficients": list(self.coefficients)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PruningPlan:
        """Inverse of ``to_dict``; a malformed dict raises ``ValueError``."""
        try:
            return cls(GroupSet.from_dict(d["groups"]), tuple(float(c) for c in d["coefficients"]))
        except (KeyError, TypeError) as e:
            raise ValueError(f"not a PruningPlan dict: {e!r}") from e
