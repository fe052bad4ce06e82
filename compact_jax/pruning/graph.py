"""The index-level dependency graph behind group discovery (DepGraph, Fang et al., CVPR 2023, Sec. 3.2).

Every axis of every value in a traced computation is a block of *nodes*, one per index. Primitive rules add:

- **ties** ``a[i] ~ b[j]``: index ``i`` of one axis and index ``j`` of another must be removed together. A tie
  between two equal axes is the identity map; slices and concatenations tie with offsets.
- **fixed** nodes: indices that may not be removed — the inputs and outputs of the traced function, convolution
  windows, positions that carry meaning (``iota``, ``argmax``, ``sort``).
- **products** from reshapes: index ``i`` of a flat axis is the tuple of indices of its factor axes (row-major).
  A flat axis follows exactly one prunable factor, the *stride map*: for a flatten ``(H, W, C) -> H·W·C`` whose
  spatial factors are fixed, channel ``c`` owns the flat indices ``{h·W·C + w·C + c}``.

``resolve`` computes the connected components (each is one removable *unit*) and whether each is fixed.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

Dims = tuple[np.ndarray, ...]  # node ids of each axis of one value


@dataclasses.dataclass
class Cost:
    """``multiplier · coeff · Π kept(axis)`` FLOPs (see ``flops.py``)."""

    multiplier: int
    coeff: int
    axes: tuple[np.ndarray, ...]


@dataclasses.dataclass(frozen=True)
class Resolution:
    """The resolved graph: ``labels[node]`` = component id; ``fixed[label]`` = the component may not be removed."""

    labels: np.ndarray
    fixed: np.ndarray


class DimGraph:
    """Nodes, ties, fixed marks, reshape products, producer marks and FLOP terms of one traced computation."""

    def __init__(self):
        self.n_nodes = 0
        self._axis_sizes: list[int] = []
        self._ties_a: list[np.ndarray] = []
        self._ties_b: list[np.ndarray] = []
        self._fixed: list[np.ndarray] = []
        self._products: list[tuple[np.ndarray, tuple[np.ndarray, ...]]] = []
        self._producers: list[tuple[np.ndarray, int]] = []
        self.costs: list[Cost] = []

    # -- building -------------------------------------------------------------------------------------------------
    def axis(self, size: int) -> np.ndarray:
        """A fresh axis of ``size`` nodes."""
        ids = np.arange(self.n_nodes, self.n_nodes + size, dtype=np.int64)
        self.n_nodes += size
        self._axis_sizes.append(size)
        return ids

    def value(self, shape: tuple[int, ...]) -> Dims:
        """Fresh axes for a value of ``shape``."""
        return tuple(self.axis(int(n)) for n in shape)

    def tie(self, a: np.ndarray, b: np.ndarray) -> None:
        """Tie ``a[k]`` to ``b[k]`` for every ``k``."""
        a, b = np.asarray(a), np.asarray(b)
        if a.shape != b.shape:
            raise AssertionError(f"tie of {a.shape} and {b.shape} node arrays")
        if a.size:
            self._ties_a.append(a)
            self._ties_b.append(b)

    def fix(self, *axes: np.ndarray) -> None:
        for ax in axes:
            if np.size(ax):
                self._fixed.append(np.asarray(ax))

    def fix_value(self, dims: Dims) -> None:
        self.fix(*dims)

    def product(self, flat: np.ndarray, factors: tuple[np.ndarray, ...]) -> None:
        """Flat index ``i`` is the row-major tuple of indices of ``factors`` (two or more, each of size > 1)."""
        self._products.append((flat, factors))

    def mark_producer(self, ax: np.ndarray, time: int) -> None:
        """``ax`` is an output (free) axis of a contraction operand, met at equation number ``time``."""
        self._producers.append((ax, time))

    def cost(self, multiplier: int, coeff: int, axes: tuple[np.ndarray, ...]) -> None:
        if coeff:
            self.costs.append(Cost(multiplier, coeff, axes))

    # -- reading --------------------------------------------------------------------------------------------------
    def axis_ids(self) -> np.ndarray:
        """For each node, the id of the axis it was allocated in."""
        return np.repeat(np.arange(len(self._axis_sizes)), self._axis_sizes)

    def producer_times(self) -> np.ndarray:
        """For each node, the first equation that used it as a contraction's output axis (``inf`` if none)."""
        times = np.full(self.n_nodes, np.inf)
        for ax, t in self._producers:
            np.minimum.at(times, ax, t)
        return times

    def resolve(self) -> Resolution:
        """Connected components and their fixedness, after deciding which factor each reshape product follows.

        A product follows its last (minor-most) factor that is not entirely fixed; further prunable factors are
        fixed (conservative: removing along two factors of one flat axis at once is not a structured slice). A
        product whose factors are all fixed fixes its flat axis. Products are decided in program order, each seeing
        the ties of the previous ones.
        """
        res = self._components()
        for flat, factors in self._products:
            fixed_node = res.fixed[res.labels]
            candidates = [k for k, f in enumerate(factors) if not fixed_node[f].all()]
            if not candidates:
                self.fix(flat)
            else:
                k = candidates[-1]
                index = np.unravel_index(np.arange(flat.size), tuple(f.size for f in factors))[k]
                self.tie(flat, factors[k][index])
                self.fix(*(factors[j] for j in candidates[:-1]))
            res = self._components()
        return res

    def _components(self) -> Resolution:
        if self._ties_a:
            a, b = np.concatenate(self._ties_a), np.concatenate(self._ties_b)
        else:
            a = b = np.zeros(0, np.int64)
        adj = scipy.sparse.coo_matrix((np.ones(a.size, np.int8), (a, b)), shape=(self.n_nodes, self.n_nodes))
        n_comp, labels = scipy.sparse.csgraph.connected_components(adj, directed=False)
        fixed = np.zeros(n_comp, bool)
        if self._fixed:
            fixed[labels[np.concatenate(self._fixed)]] = True
        return Resolution(labels=labels, fixed=fixed)
