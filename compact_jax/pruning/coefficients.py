"""Pruning coefficients → kept units (COM-PACT, Sec. "Pruning Coefficient Search").

Coefficient ``c_i ∈ [0, 1]`` is the fraction of group ``i``'s units removed:

    n_removed = min(floor(c_i · n + 1e-4), n - 1)

(floor, so at most the fraction ``c_i`` goes; the 1e-4 makes ``c = k/n`` remove exactly ``k`` despite float32
rounding; at least one unit always stays). The ``n_removed`` least important units — ``rank < n_removed`` — go.
Everything here is ``jit``/``vmap``-compatible in ``c``: the threshold is traced, the ranks are constants, so a new
``c`` never recompiles. This is the one place that turns ``c`` into kept indices; masks, sparsity, FLOPs and
compaction all read it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from compact_jax.pruning.types import Group, GroupSet

_TOLERANCE = 1e-4


def check_coefficients(groups: GroupSet, c) -> jax.Array:
    """``c`` as a float32 vector with one entry per group.

    A wrong length raises ``ValueError``; so does a concrete entry that is NaN or outside [0, 1], naming its group.
    Traced values (under ``jit``/``vmap``) cannot be checked: they are clipped to [0, 1], and NaN prunes nothing.
    """
    c = jnp.asarray(c, jnp.float32)
    if c.shape != (len(groups),):
        raise ValueError(
            f"c must have shape ({len(groups)},), one coefficient per group {list(groups.names)}; got shape {c.shape}"
        )
    if isinstance(c, jax.core.Tracer):
        return jnp.where(jnp.isnan(c), 0.0, jnp.clip(c, 0.0, 1.0))
    for i, v in enumerate(np.asarray(c)):
        if not 0.0 <= v <= 1.0:  # False for NaN too
            raise ValueError(f"c[{i}] = {v} for group {groups.names[i]!r} must be a number in [0, 1]")
    return c


def n_removed(group: Group, c_i: jax.Array) -> jax.Array:
    """How many of ``group``'s units coefficient ``c_i`` removes."""
    n = group.n_units
    return jnp.minimum(jnp.floor(c_i * n + _TOLERANCE), n - 1).astype(jnp.int32)


def keep_units(group: Group, c_i: jax.Array) -> jax.Array:
    """Boolean ``(n_units,)``: the units that stay."""
    return jnp.asarray(group.rank, jnp.int32) >= n_removed(group, c_i)


def axis_keeps(groups: GroupSet, c: jax.Array) -> dict[tuple[str, int], jax.Array]:
    """For each parameter axis some group touches, a boolean vector of the indices that stay.

    ``c`` must already be checked (``check_coefficients``). Indices of an axis outside every group stay.
    """
    keeps: dict[tuple[str, int], jax.Array] = {}
    for i, group in enumerate(groups):
        units = keep_units(group, c[i])
        for m in group.members:
            uoi = np.asarray(m.unit_of_index)
            keep = jnp.where(uoi >= 0, units[np.maximum(uoi, 0)], True)
            key = (m.path, m.axis)
            keeps[key] = keeps[key] & keep if key in keeps else keep
    return keeps


def concrete_coefficients(groups: GroupSet, c) -> jax.Array:
    """``check_coefficients`` for callers that need actual values (compaction, FLOPs): a traced ``c`` is an error."""
    if isinstance(c, jax.core.Tracer):
        raise ValueError("this needs concrete coefficients; it cannot run under jit/vmap with a traced c")
    return check_coefficients(groups, c)


def kept_units(groups: GroupSet, c) -> list[np.ndarray]:
    """The original indices of the units each group keeps, in increasing order."""
    c = concrete_coefficients(groups, c)
    return [np.flatnonzero(np.asarray(keep_units(g, c[i]))) for i, g in enumerate(groups)]
