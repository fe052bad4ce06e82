"""Compensation: refit what reads a pruned unit so that its loss changes the next layer's output as little as the
calibration data allows (the "prune, then reconstruct the layer" step of layer-wise pruning; OBS, Hassibi & Stork
1993; the least-squares reconstruction of ThiNet, Luo et al. 2017, and of OBC/SparseGPT, Frantar & Alistarh 2022).

Every consumer (``calibration.Consumer``) computes ``y = x W + b`` on its input features ``x`` (a dense layer's
input; a convolution's input patches). Pruning removes the features of removed units, ``R``; ``K`` stay. With the
calibration moments ``μ = E[x]`` and ``C = Cov(x)``:

- ``"none"``: ``W`` and ``b`` as they are (the removed inputs are zeroed by the masks).
- ``"mean"``: each removed feature is replaced by its mean, folded into the bias: ``b' = b + μ_R W_R``. Exact in
  expectation (the mean output is unchanged) for dense layers and VALID convolutions, whose every output position
  sees a full window of the input; with SAME padding the patch mean includes the padded zeros, so it is the mean
  over positions.
- ``"lstsq"``: the kept weights are refit by ridge least squares to reproduce the dense output, with an intercept:

      W'_K = argmin E‖x_K W'_K + b' − (x W + b)‖² + λ‖W'_K − W_K‖²  =  W_K + (C_KK + λI)⁻¹ C_KR W_R
      b'   = b + μ_R W_R − μ_K (W'_K − W_K)

  ``λ = ridge · mean(diag C)`` (ridge toward the dense weights: as ``ridge → ∞`` it becomes ``"mean"``).

The refit must run for every candidate of a population inside one vmapped, jitted evaluation, so nothing may
depend on ``c`` but array values. Units go in rank order, so if a consumer reads one group (plus inputs no group
prunes), its kept features are, in the order "unprunable, then by decreasing rank", always a *prefix* ``K``.
``prepare`` factors ``H = C + λI`` once in that order (float64, NumPy): ``H = L Lᵀ``, and the leading block of
``L⁻¹`` is ``(L_KK)⁻¹``, so for any ``c``

      (C_KK + λI)⁻¹ = (L⁻¹)_KKᵀ (L⁻¹)_KK,    Δ = (M L⁻¹ M)ᵀ (M L⁻¹ M) (M C (I − M) W)

with ``M = diag(keep)``: three masked matrix products per consumer and candidate, no factorisation (and no LAPACK
call, whose batched CPU kernels can deadlock XLA's thread pool on few cores). A consumer that reads several groups
(a concatenation of two pruned layers) has no such prefix; it solves ``(M C M + λM + (I − M)) Δ = M C (I − M) W``
by Gauss–Jordan elimination in a ``fori_loop`` (SPD, no pivoting), ``O(d³)`` per candidate.

Each consumer is refit on the *dense* network's inputs (its own moments), independently of the others: a
population of coefficient vectors needs no new statistics. Where a refit layer's inputs are themselves pruned
and refit upstream, they are close to the dense ones, which is what each upstream refit aims for.

``compensate`` returns the params at the dense shapes with the consumers' kernels and biases replaced (the output
units a consumer loses are zeroed later by the masks); ``masked_params(groups, compensate(...), c)`` is the pruned
model and ``compact(groups, compensate(...), c)`` the same model physically smaller (compaction slices whatever
values the params hold).

A consumer whose output goes through a ``KeptUnitsLayerNorm`` that the *same* group prunes (TOLD's Q heads:
``q/Dense_0`` → LayerNorm → tanh → ``q/Dense_1``) is compensated at ``q/Dense_1``, on the post-tanh features, like
any other. That is exact for the removed units' mean, but not for the kept ones: the norm re-standardises them over
fewer units, so their statistics shift by roughly the removed fraction of the norm's mean and variance, which the
refit (made on the dense statistics) does not see. A consumer with no bias leaf gets no compensation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from compact_jax.pruning.calibration import Calibration
from compact_jax.pruning.coefficients import axis_keeps, check_coefficients
from compact_jax.pruning.masks import masked_params
from compact_jax.pruning.paths import check_params
from compact_jax.pruning.types import GroupSet

COMPENSATIONS = ("none", "mean", "lstsq")
DEFAULT_RIDGE = 1e-3


def check_method(method: str) -> str:
    if method not in COMPENSATIONS:
        raise ValueError(f"unknown compensation {method!r}; choose one of {list(COMPENSATIONS)}")
    return method


@struct.dataclass
class Compensation:
    """Everything ``compensate`` needs, prepared once from a ``Calibration`` for ranked groups (``prepare``).

    Static: ``method``, the ``consumers``, the unit ranks they were prepared for (``ranks``: group name → rank) and,
    per consumer, the feature ``order`` that makes the kept features a prefix (``None``: several groups, solved
    directly). Arrays: per consumer ``mean``, ``cov`` and ``l_inv`` (``L⁻¹`` of ``C + λI`` in ``order``; ``None``
    without a prefix or for ``"mean"``) and the ridge ``lam``.
    """

    method: str = struct.field(pytree_node=False)
    consumers: tuple = struct.field(pytree_node=False)
    ranks: tuple = struct.field(pytree_node=False)
    order: tuple = struct.field(pytree_node=False)
    mean: tuple
    cov: tuple
    l_inv: tuple
    lam: tuple


def prepare(groups: GroupSet, calibration: Calibration | None, method: str = "lstsq",
            ridge: float = DEFAULT_RIDGE) -> Compensation | None:
    """The ``Compensation`` of ``method`` for ``groups`` (their current unit ranks) from ``calibration``;
    ``None`` for ``"none"``."""
    check_method(method)
    if not ridge >= 0:
        raise ValueError(f"ridge must be >= 0, got {ridge}")
    if method == "none":
        return None
    if calibration is None:
        raise ValueError(f"compensation {method!r} needs a Calibration (pruning.calibrate)")
    consumers, order, mean, cov, l_inv, lam, used = [], [], [], [], [], [], set()
    for i, cons in enumerate(calibration.consumers):
        if cons.bias is None:
            continue
        units = [(gi, cons.feature_units(groups, gi)) for gi in range(len(groups))]
        units = [(gi, u) for gi, u in units if (u >= 0).any()]
        if not units:
            continue
        c64 = np.asarray(calibration.cov[i], np.float64)
        lam_i = ridge * max(float(np.mean(np.diag(c64))), 1e-12)
        perm, inv = None, None
        if len(units) == 1 and method == "lstsq":
            gi, u = units[0]
            rank = np.where(u >= 0, np.asarray(groups[gi].rank)[np.maximum(u, 0)], np.iinfo(np.int32).max)
            perm = np.argsort(-rank, kind="stable")  # unprunable first, then the units removed last
            h = c64[np.ix_(perm, perm)] + lam_i * np.eye(perm.size)
            inv = jnp.asarray(np.linalg.inv(np.linalg.cholesky(h)), jnp.float32)
            perm = tuple(int(k) for k in perm)
        used.update(gi for gi, _ in units)
        consumers.append(cons)
        order.append(perm)
        mean.append(calibration.mean[i])
        cov.append(calibration.cov[i])
        l_inv.append(inv)
        lam.append(jnp.float32(lam_i))
    ranks = tuple((groups[gi].name, groups[gi].rank) for gi in sorted(used))
    return Compensation(method, tuple(consumers), ranks, tuple(order), tuple(mean), tuple(cov), tuple(l_inv),
                        tuple(lam))


def compensate(groups: GroupSet, params, c, compensation: Compensation | None):
    """``params`` with every prepared consumer's kernel and bias refit for the units ``c`` removes (see the module
    docstring); unmasked, at the dense shapes. jit- and vmap-compatible in ``c``; ``None`` returns ``params``."""
    leaves = list(check_params(groups, params))
    if compensation is None:
        return params
    for name, rank in compensation.ranks:
        if groups[name].rank != rank:
            raise ValueError(f"the compensation was prepared for other unit ranks of group {name!r}; prepare it "
                             "again for these groups")
    keeps = axis_keeps(groups, check_coefficients(groups, c))
    index = {p: i for i, p in enumerate(groups.leaf_paths)}
    for cons, order, mu, cov, l_inv, lam in zip(compensation.consumers, compensation.order, compensation.mean,
                                                compensation.cov, compensation.l_inv, compensation.lam):
        keep = cons.feature_keep(keeps)
        k, b = index[cons.kernel], index[cons.bias]
        w = cons.matrix(leaves[k])
        kept = jnp.asarray(keep, w.dtype)
        removed_w = (1.0 - kept)[:, None] * w
        bias = leaves[b] + mu @ removed_w
        if compensation.method == "lstsq":
            rhs = kept[:, None] * (cov @ removed_w)
            if order is not None:
                perm = np.asarray(order)
                m = kept[perm]
                l_kk = m[:, None] * l_inv * m[None, :]
                delta = jnp.zeros_like(w).at[perm].set(l_kk.T @ (l_kk @ rhs[perm]))
            else:
                a = kept[:, None] * cov * kept[None, :] + jnp.diag(lam * kept + (1.0 - kept))
                delta = _spd_solve(a, rhs)
            bias = bias - mu @ delta
            leaves[k] = cons.unmatrix(w + delta).astype(leaves[k].dtype)
        leaves[b] = bias.astype(leaves[b].dtype)
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(params), leaves)


def _spd_solve(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a⁻¹ b`` for symmetric positive definite ``a`` by Gauss–Jordan elimination without pivoting (pure XLA)."""

    def step(i, ab):
        a, b = ab
        row_a, row_b = a[i] / a[i, i], b[i] / a[i, i]
        col = a[:, i].at[i].set(0.0)
        a = (a - col[:, None] * row_a[None, :]).at[i].set(row_a)
        b = (b - col[:, None] * row_b[None, :]).at[i].set(row_b)
        return a, b

    return jax.lax.fori_loop(0, a.shape[0], step, (a, b))[1]


def pruned_params(groups: GroupSet, params, c, compensation: Compensation | None = None):
    """The pruned model at the dense shapes: ``masked_params(groups, compensate(...), c)`` (jit/vmap-able in c)."""
    return masked_params(groups, compensate(groups, params, c, compensation), c)


def compensation_error(groups: GroupSet, params, c, calibration: Calibration,
                       compensation: Compensation | None) -> dict[str, float]:
    """Per consumer, ``E‖y_pruned − y_dense‖² / E‖y_dense − E y_dense‖²`` predicted from the calibration moments
    (the relative output error a compensation leaves; a diagnostic, concrete ``c`` only)."""
    c = check_coefficients(groups, c)
    comp = compensate(groups, params, c, compensation)
    keeps = axis_keeps(groups, c)
    index = {p: i for i, p in enumerate(groups.leaf_paths)}
    dense_leaves, comp_leaves = check_params(groups, params), check_params(groups, comp)
    out = {}
    for i, cons in enumerate(calibration.consumers):
        keep = cons.feature_keep(keeps)
        if keep is None:
            continue
        w = np.asarray(cons.matrix(dense_leaves[index[cons.kernel]]), np.float64)
        w2 = np.asarray(cons.matrix(comp_leaves[index[cons.kernel]]), np.float64) * np.asarray(keep)[:, None]
        mu, cov = np.asarray(calibration.mean[i], np.float64), np.asarray(calibration.cov[i], np.float64)
        bias_shift = 0.0
        if cons.bias is not None:
            bias_shift = (np.asarray(comp_leaves[index[cons.bias]], np.float64)
                          - np.asarray(dense_leaves[index[cons.bias]], np.float64))
        d = w2 - w
        mean_err = mu @ d + bias_shift
        err = np.trace(d.T @ cov @ d) + float(np.sum(mean_err ** 2))
        out[cons.kernel] = float(err / max(np.trace(w.T @ cov @ w), 1e-30))
    return out
