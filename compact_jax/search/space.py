"""The search space of the coefficient search: which groups CMA-ES sets, and the bounded map from its samples.

CMA-ES samples an unbounded ``x ∈ R^d`` (one entry per searched group); the controller is pruned with

    c_i = c_max · (1 + sin x_i) / 2  ∈ [0, c_max]        (groups not searched stay at c = 0)

and CMA is told the unclipped sample it drew: clipping what it is told would bias its covariance (REFERENCE.md,
"evosax 0.3"). ``c_max < 1`` keeps every searched group from being cut to its last unit. The paper leaves its
coupling groups unpruned (COM-PACT, Sec. "Pruning Coefficient Search"); ``SearchSpace.of`` does the same by default.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable

import jax
import jax.numpy as jnp
import numpy as np

from compact_jax.pruning import COMPONENT, Group, GroupSet


@dataclasses.dataclass(frozen=True)
class SearchSpace:
    """``searched``: indices (into the ``GroupSet``) of the groups the search sets; ``names`` their names."""

    n_groups: int
    searched: tuple[int, ...]
    names: tuple[str, ...]
    max_coefficient: float = 0.95

    def __post_init__(self):
        if not self.searched:
            raise ValueError("the search space has no group to prune")
        if len(set(self.searched)) != len(self.searched) or not all(0 <= i < self.n_groups for i in self.searched):
            raise ValueError(f"searched group indices {self.searched} must be distinct and in [0, {self.n_groups})")
        if len(self.names) != len(self.searched):
            raise ValueError("one name per searched group")
        if not 0.0 < self.max_coefficient <= 1.0:
            raise ValueError(f"max_coefficient must be in (0, 1], got {self.max_coefficient}")

    @classmethod
    def of(
        cls,
        groups: GroupSet,
        which: Callable[[Group], bool] | Iterable[str] | None = None,
        max_coefficient: float = 0.95,
    ) -> SearchSpace:
        """The groups chosen by ``which`` (a predicate or group names; default: every component-specific group)."""
        if which is None:
            which = lambda g: g.kind == COMPONENT  # noqa: E731
        if callable(which):
            idx = [i for i, g in enumerate(groups) if which(g)]
        else:
            idx = [groups.index(name) for name in which]  # raises naming an unknown group
        return cls(len(groups), tuple(idx), tuple(groups[i].name for i in idx), max_coefficient)

    @property
    def dim(self) -> int:
        return len(self.searched)

    def coefficients(self, x: jax.Array) -> jax.Array:
        """Full coefficient vectors ``(..., n_groups)`` from samples ``x`` ``(..., dim)`` (jit/vmap-friendly)."""
        x = jnp.asarray(x, jnp.float32)
        if x.shape[-1:] != (self.dim,):
            raise ValueError(f"samples must have a last axis of {self.dim} (the searched groups), got {x.shape}")
        sub = self.max_coefficient * 0.5 * (1.0 + jnp.sin(x))
        return jnp.zeros(x.shape[:-1] + (self.n_groups,), jnp.float32).at[..., jnp.asarray(self.searched)].set(sub)

    def sample_for(self, c_searched) -> np.ndarray:
        """The sample ``x`` (in [−π/2, π/2]) that maps to the searched coefficients ``c_searched`` (dim,)."""
        c = np.asarray(c_searched, np.float64)
        if c.shape != (self.dim,) or not np.all((c >= 0) & (c <= self.max_coefficient)):
            raise ValueError(f"need {self.dim} coefficients in [0, {self.max_coefficient}], got {c}")
        return np.arcsin(np.clip(2.0 * c / self.max_coefficient - 1.0, -1.0, 1.0)).astype(np.float32)
