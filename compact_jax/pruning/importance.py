"""Unit importance inside each group, computed once from the dense model (DepGraph, Fang et al., CVPR 2023,
Sec. 3.3: group-level importance).

Weight scores sum, over every member of the unit's group, the values of the weights belonging to it — producer
filters and biases, norm scales, consumer columns:

- ``"l2"``: the group L2 norm, ``sqrt(Σ w²)`` (the default);
- ``"l1"``: ``Σ |w|``;
- ``"taylor"``: first-order Taylor, ``Σ |w · ∂L/∂w|`` with ``grads = jax.grad(loss)(params, *batch)`` on a batch.

Data-driven scores read a ``Calibration`` (``calibration.calibrate``): each is the error a removal causes in the
outputs of the layers that read the unit (its consumers, ``y = x W + b``; ``B`` = the unit's input features there,
one for a dense layer, k·k for a conv channel, H·W after a flatten), summed over its consumers — one score for each
compensation (``compensation.py``), so that the units ranked last are the ones that compensation loses least with:

- ``"activation"``: ``E‖x_B W_B‖²``, the energy the unit sends on (no compensation: it all vanishes);
- ``"variance"``: ``E‖(x_B − μ_B) W_B‖²``, the output change when the unit is replaced by its mean (``"mean"``);
- ``"obs"``: greedy Optimal Brain Surgeon (Hassibi & Stork 1993) on ``H = C + λI`` — at each step the unit whose
  removal, with the remaining kept inputs refit by least squares (``"lstsq"``), adds the least output error
  ``tr(W_Bᵀ [(H⁻¹)_BB]⁻¹ W_B)`` goes first, and the refit weights and ``H⁻¹`` are updated (Frantar & Alistarh 2022,
  OBC) — an ordering, not independent scores: the rank is the step at which the unit is removed.

A group that no calibrated consumer reads falls back to ``"l2"``. Units are removed least important first.
"""

from __future__ import annotations

import numpy as np

from compact_jax.pruning.calibration import Calibration
from compact_jax.pruning.coefficients import concrete_coefficients, keep_units
from compact_jax.pruning.compensation import DEFAULT_RIDGE
from compact_jax.pruning.paths import check_params
from compact_jax.pruning.types import GroupSet

WEIGHT_METHODS = ("l2", "l1", "taylor")
DATA_METHODS = ("activation", "variance", "obs")
METHODS = WEIGHT_METHODS + DATA_METHODS


def check_method(method: str) -> str:
    if method not in METHODS:
        raise ValueError(f"unknown importance method {method!r}; choose one of {list(METHODS)}")
    return method


def unit_scores(groups: GroupSet, params, method: str = "l2", grads=None, calibration: Calibration | None = None
                ) -> list[np.ndarray]:
    """One array of ``n_units`` scores per group (higher = more important)."""
    check_method(method)
    if method in DATA_METHODS:
        if calibration is None:
            raise ValueError(f"importance {method!r} needs a calibration (compact_jax.pruning.calibrate)")
        return _data_scores(groups, params, method, calibration)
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


def rank(groups: GroupSet, params, method: str = "l2", grads=None, calibration: Calibration | None = None,
         removed_first=None) -> GroupSet:
    """``groups`` with every group's units ranked by ``method`` on ``params`` (ties keep unit order).

    ``removed_first``: coefficients whose removed units stay the least important, in their current order (to
    prune a pruned model further: any coefficient at least as large removes them first); the others are ranked
    by ``method`` after them.
    """
    scores = unit_scores(groups, params, method, grads, calibration)
    if removed_first is None:
        removed = [np.zeros(g.n_units, bool) for g in groups]
    else:
        c = concrete_coefficients(groups, removed_first)
        removed = [~np.asarray(keep_units(g, c[i])) for i, g in enumerate(groups)]
    ranks = []
    for g, s, gone in zip(groups, scores, removed):
        old = np.asarray(g.rank)
        order = np.lexsort((np.where(gone, 0.0, s), np.where(gone, old, 0), ~gone))
        ranks.append(np.argsort(order, kind="stable"))
    return groups.with_ranks(ranks)



def _data_scores(groups: GroupSet, params, method: str, calibration: Calibration) -> list[np.ndarray]:
    leaves = check_params(groups, params)
    index = {p: i for i, p in enumerate(groups.leaf_paths)}
    fallback = unit_scores(groups, params, "l2")
    scores = []
    for gi, group in enumerate(groups):
        reads = []  # (moment, W Wᵀ, feature units) of every consumer reading this group
        for ci, cons in enumerate(calibration.consumers):
            units = cons.feature_units(groups, gi)
            if (units >= 0).any():
                w = np.asarray(cons.matrix(leaves[index[cons.kernel]]), np.float64)
                moment = (calibration.second_moment(ci) if method == "activation"
                          else np.asarray(calibration.cov[ci], np.float64))
                reads.append((moment, w @ w.T, units))
        if not reads:
            scores.append(fallback[gi])
        elif method == "obs":
            order = _obs_order(reads, group.n_units)
            s = np.empty(group.n_units)
            s[order] = np.arange(group.n_units)
            scores.append(s)
        else:
            s = np.zeros(group.n_units)
            for moment, ww, units in reads:
                inside = units >= 0
                one_hot = np.zeros((units.size, group.n_units))
                one_hot[np.flatnonzero(inside), units[inside]] = 1.0
                s += np.einsum("fu,fg,gu->u", one_hot, moment * ww, one_hot)
            scores.append(np.sqrt(np.maximum(s, 0.0)))
    return scores


def _obs_order(reads, n_units: int) -> list[int]:
    """Greedy OBS elimination order of a group's units (see the module docstring): removed first, first."""
    state = []
    for cov, ww, units in reads:
        lam = DEFAULT_RIDGE * max(float(np.mean(np.diag(cov))), 1e-12)
        h_inv = np.linalg.inv(cov + lam * np.eye(cov.shape[0]))
        feats = [np.flatnonzero(units == u) for u in range(n_units)]
        state.append([h_inv, ww.copy(), feats])
    alive = np.ones(n_units, bool)
    order = []
    for _ in range(n_units):
        err = np.zeros(n_units)
        for h_inv, ww, feats in state:
            by_size: dict[int, list[int]] = {}
            for u in np.flatnonzero(alive):
                if feats[u].size:
                    by_size.setdefault(feats[u].size, []).append(int(u))
            for size, us in by_size.items():
                idx = np.stack([feats[u] for u in us])
                h = h_inv[idx[:, :, None], idx[:, None, :]]
                p = ww[idx[:, :, None], idx[:, None, :]]
                err[us] += (p[:, 0, 0] / h[:, 0, 0] if size == 1
                            else np.trace(np.linalg.solve(h, p), axis1=1, axis2=2))
        err[~alive] = np.inf
        u = int(np.argmin(err))
        order.append(u)
        alive[u] = False
        for st in state:
            h_inv, ww, feats = st
            b = feats[u]
            if not b.size:
                continue
            # remove features b: refit the rest (W ← W − U W_b) and downdate H⁻¹, with U = H⁻¹_{:b} [(H⁻¹)_bb]⁻¹
            u_mat = np.linalg.solve(h_inv[np.ix_(b, b)], h_inv[b, :]).T
            ww_b = ww[b, :]
            ww = ww - u_mat @ ww_b - ww_b.T @ u_mat.T + u_mat @ ww[np.ix_(b, b)] @ u_mat.T
            h_inv = h_inv - u_mat @ h_inv[b, :]
            st[0], st[1] = h_inv, ww
    return order
