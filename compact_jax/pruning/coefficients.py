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

import fnmatch

import jax
import jax.numpy as jnp
import numpy as np

from compact_jax.pruning.types import Group, GroupSet

_TOLERANCE = 1e-4


def check_coefficients(groups: GroupSet, c) -> np.ndarray | jax.Array:
    """``c`` as a float32 vector with one entry per group: a NumPy array when concrete, traced otherwise.

    A wrong length raises ``ValueError``; so does a concrete entry that is NaN or outside [0, 1], naming its group.
    Traced values (under ``jit``/``vmap``) cannot be checked: they are clipped to [0, 1], and NaN prunes nothing.
    """
    if isinstance(c, jax.core.Tracer):
        if c.shape != (len(groups),):
            raise ValueError(_shape_message(groups, c.shape))
        c = c.astype(jnp.float32)
        return jnp.where(jnp.isnan(c), 0.0, jnp.clip(c, 0.0, 1.0))
    values = np.asarray(c, np.float64)
    if values.shape != (len(groups),):
        raise ValueError(_shape_message(groups, values.shape))
    for i, v in enumerate(values):
        if not 0.0 <= v <= 1.0:  # False for NaN too
            raise ValueError(f"c[{i}] = {v:g} for group {groups.names[i]!r} must be a number in [0, 1]")
    return values.astype(np.float32)


def _shape_message(groups: GroupSet, shape) -> str:
    return f"c must have shape ({len(groups)},), one coefficient per group {list(groups.names)}; got shape {shape}"


def _xp(c):
    """NumPy for concrete coefficients (what ``check_coefficients`` returns for them), jax.numpy for traced ones."""
    return np if isinstance(c, (np.ndarray, np.generic)) else jnp


def n_removed(group: Group, c_i):
    """How many of ``group``'s units coefficient ``c_i`` removes."""
    xp = _xp(c_i)
    n = group.n_units
    return xp.minimum(xp.floor(c_i * np.float32(n) + np.float32(_TOLERANCE)), n - 1).astype(np.int32)


def keep_units(group: Group, c_i):
    """Boolean ``(n_units,)``: the units that stay."""
    return np.asarray(group.rank, np.int32) >= n_removed(group, c_i)


def axis_keeps(groups: GroupSet, c) -> dict[tuple[str, int], np.ndarray | jax.Array]:
    """For each parameter axis some group touches, a boolean vector of the indices that stay.

    ``c`` must come from ``check_coefficients``: NumPy in, NumPy out (no compilation); traced in, traced out.
    Indices of an axis outside every group stay.
    """
    xp = _xp(c)
    keeps: dict = {}
    for i, group in enumerate(groups):
        units = keep_units(group, c[i])
        for m in group.members:
            uoi = np.asarray(m.unit_of_index)
            keep = xp.where(uoi >= 0, units[np.maximum(uoi, 0)], True)
            key = (m.path, m.axis)
            keeps[key] = keeps[key] & keep if key in keeps else keep
    return keeps


def concrete_coefficients(groups: GroupSet, c) -> np.ndarray:
    """``check_coefficients`` for callers that need actual values (compaction, FLOPs): a traced ``c`` is an error."""
    if isinstance(c, jax.core.Tracer):
        raise ValueError("this needs concrete coefficients; it cannot run under jit/vmap with a traced c")
    return check_coefficients(groups, c)


def kept_units(groups: GroupSet, c) -> list[np.ndarray]:
    """The original indices of the units each group keeps, in increasing order."""
    c = concrete_coefficients(groups, c)
    return [np.flatnonzero(keep_units(g, c[i])) for i, g in enumerate(groups)]


ROUNDINGS = ("up", "nearest")


def round_kept_units(groups: GroupSet, c, multiple: int, patterns: tuple[str, ...] = ("*",),
                     mode: str = "up") -> np.ndarray:
    """Coefficients like ``c`` whose matching groups keep a multiple of ``multiple`` units (at most all of them).

    For deployment: CPU kernels (XLA's convolutions, the GEMM micro-kernels) run fastest at widths that fill whole
    vector registers and tiles, and a pruned layer of 31 channels can be slower than the dense one of 32 (on the
    2-core AVX-512 box a 537 × 388 × 388 product ran at 183 GFLOP/s, 537 × 384 × 384 at 225).

    ``mode="up"`` keeps more units than ``c`` asked, never fewer, so the result prunes a subset of what ``c``
    prunes (what a search uses: it removes nothing the search did not); ``"nearest"`` rounds the kept count to the
    nearest multiple (half up, at least one multiple), so the sparsity stays near ``c``'s (what a sweep at a target
    sparsity uses). Either way the result is another controller: re-verify its stability. ``patterns``: shell
    patterns on group names (``fnmatch``), e.g. ``("encoder/Conv_*",)``; other groups keep their coefficient.
    """
    if multiple < 1:
        raise ValueError(f"multiple must be >= 1, got {multiple}")
    if mode not in ROUNDINGS:
        raise ValueError(f"mode must be one of {ROUNDINGS}, got {mode!r}")
    c = concrete_coefficients(groups, c).copy()
    matched = [i for i, g in enumerate(groups) if any(fnmatch.fnmatchcase(g.name, p) for p in patterns)]
    if not matched:
        raise ValueError(f"no group matches {list(patterns)}; groups are {list(groups.names)}")
    for i in matched:
        n = groups[i].n_units
        kept = n - int(n_removed(groups[i], c[i]))
        if mode == "up":
            kept = -(-kept // multiple) * multiple
        else:
            kept = max(multiple, (2 * kept + multiple) // (2 * multiple) * multiple)
        kept = min(n, kept)
        c[i] = np.float32((n - kept) / n)
    return c
