"""Calibration moments, compensation (mean folding, least-squares refit) and data-driven importance
(compact_jax.pruning): exact against direct computations on toy models."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pruning_models as pm
import pytest

from compact_jax.pruning import (
    calibrate,
    compact,
    compensate,
    expand,
    find_consumers,
    find_groups,
    masked_params,
    prepare,
    pruned_params,
    rank,
    unit_scores,
)
from compact_jax.pruning.coefficients import axis_keeps
from compact_jax.pruning.compensation import compensation_error

_SETUPS: dict = {}


def _setup(case, n=256):
    """(fn, params, groups, calibration batch, calibration) of a toy case, built once."""
    if case not in _SETUPS:
        _, fn, inputs = pm.build(case)
        params = pm.init(case)
        groups = find_groups(fn, params, *inputs)
        rng = np.random.default_rng(3)
        x = jnp.asarray(1.0 + rng.standard_normal((n, *inputs[0].shape[1:])), jnp.float32)  # non-zero mean
        _SETUPS[case] = (fn, params, groups, x, calibrate(fn, params, x, groups=groups, chunk=100))
    return _SETUPS[case]


def test_consumers_are_found_with_their_bias_and_layout():
    fn, params, groups, x, cal = _setup("conv_flatten")
    cons = {c.kernel: c for c in find_consumers(fn, params, x[:1])}
    assert set(cons) == {"conv0/kernel", "conv1/kernel", "fc/kernel", "out/kernel"}
    assert cons["conv1/kernel"].kind == "conv" and cons["conv1/kernel"].bias == "conv1/bias"
    assert cons["conv1/kernel"].n_features == 3 * 3 * 4 and cons["fc/kernel"].n_features == 2 * 2 * 5
    # with groups: the first conv reads the (fixed) input, nothing to compensate
    assert [c.kernel for c in cal.consumers] == ["conv1/kernel", "fc/kernel", "out/kernel"]


def test_calibration_moments_equal_the_direct_ones():
    fn, params, groups, x, cal = _setup("conv_flatten")
    # conv1's input: relu(conv0(x)); its patches are the rows of the im2col matrix
    h = jax.nn.relu(jax.lax.conv_general_dilated(x, params["params"]["conv0"]["kernel"], (2, 2), "VALID",
                                                 dimension_numbers=("NHWC", "HWIO", "NHWC"))
                    + params["params"]["conv0"]["bias"])
    i = cal.index("conv1/kernel")
    patches = np.asarray(cal.consumers[i].features(h), np.float64)
    assert cal.rows[i] == patches.shape[0] == x.shape[0] * 2 * 2
    np.testing.assert_allclose(cal.mean[i], patches.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(cal.cov[i], np.cov(patches.T, bias=True), rtol=1e-4, atol=1e-5)
    # the patch features times the kernel matrix are the convolution
    y = jax.lax.conv_general_dilated(h, params["params"]["conv1"]["kernel"], (1, 1), "VALID",
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    w = cal.consumers[i].matrix(params["params"]["conv1"]["kernel"])
    np.testing.assert_allclose(patches @ np.asarray(w), np.asarray(y).reshape(-1, w.shape[1]), atol=1e-4)


@pytest.mark.parametrize("case", ["conv_flatten", "concat", "norm", "shared_input"])
@pytest.mark.parametrize("method", ["mean", "lstsq"])
def test_compacted_compensated_model_equals_the_masked_one(case, method):
    fn, params, groups, x, cal = _setup(case)
    c = np.linspace(0.2, 0.6, len(groups)).astype(np.float32)
    pruned = pruned_params(groups, params, c, prepare(groups, cal, method))
    small, widths = compact(groups, compensate(groups, params, c, prepare(groups, cal, method)), c)
    _, small_fn, _ = pm.build(case, widths)
    np.testing.assert_allclose(np.asarray(jax.jit(small_fn)(small, x)), np.asarray(jax.jit(fn)(pruned, x)),
                               rtol=0, atol=1e-5)


def test_compensation_is_vmappable_and_jit_stable_in_the_coefficients():
    fn, params, groups, x, cal = _setup("conv_flatten")
    cs = np.stack([np.full(len(groups), v, np.float32) for v in (0.0, 0.3, 0.6)])
    comp = prepare(groups, cal, "lstsq")
    batched = jax.jit(jax.vmap(lambda c, comp: pruned_params(groups, params, c, comp), in_axes=(0, None)))(cs, comp)
    for k, c in enumerate(cs):
        one = pruned_params(groups, params, c, comp)
        for a, b in zip(jax.tree.leaves(batched), jax.tree.leaves(one)):
            np.testing.assert_allclose(np.asarray(a[k]), np.asarray(b), rtol=1e-4, atol=1e-5)
    # nothing removed: every compensation is the identity
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(jax.tree.map(lambda t: t[0], batched))):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6)


def test_mean_folding_keeps_the_mean_output_and_lstsq_is_the_least_squares_refit():
    fn, params, groups, x, cal = _setup("concat")
    c = np.zeros(len(groups), np.float32)
    c[groups.index("a")] = 0.6  # 3 of a's 5 units
    a = jax.nn.relu(x @ params["params"]["a"]["kernel"] + params["params"]["a"]["bias"])
    b = jnp.tanh(x @ params["params"]["b"]["kernel"] + params["params"]["b"]["bias"])
    feats = np.asarray(jnp.concatenate([a, b], -1), np.float64)
    dense = np.asarray(fn(params, x), np.float64)
    kept = np.concatenate([np.asarray(groups["a"].rank) >= 3, np.ones(4, bool)])
    mean_model = np.asarray(fn(pruned_params(groups, params, c, prepare(groups, cal, "mean")), x), np.float64)
    np.testing.assert_allclose(mean_model.mean(0), dense.mean(0), atol=1e-4)
    # lstsq with a vanishing ridge: the ordinary least-squares fit of the dense output on the kept features
    design = np.concatenate([feats[:, kept], np.ones((x.shape[0], 1))], axis=1)
    fit = design @ np.linalg.lstsq(design, dense, rcond=None)[0]
    exact = prepare(groups, cal, "lstsq", ridge=1e-7)
    lstsq_model = np.asarray(fn(pruned_params(groups, params, c, exact), x), np.float64)
    np.testing.assert_allclose(lstsq_model, fit, atol=2e-3)
    assert np.mean((lstsq_model - dense) ** 2) < np.mean((mean_model - dense) ** 2)
    # the predicted errors match the measured ones
    predicted = compensation_error(groups, params, c, cal, exact)["out/kernel"]
    measured = np.mean(np.sum((lstsq_model - dense) ** 2, 1)) / np.mean(np.sum((dense - dense.mean(0)) ** 2, 1))
    assert predicted == pytest.approx(measured, rel=1e-2)


def test_data_driven_importance():
    fn, params, groups, x, cal = _setup("concat")
    gi = groups.index("a")
    a = np.asarray(jax.nn.relu(x @ params["params"]["a"]["kernel"] + params["params"]["a"]["bias"]), np.float64)
    w_rows = np.asarray(params["params"]["out"]["kernel"], np.float64)[:5]
    energy = np.sqrt(np.mean(a ** 2, 0) * np.sum(w_rows ** 2, 1))
    np.testing.assert_allclose(unit_scores(groups, params, "activation", calibration=cal)[gi], energy, rtol=1e-4)
    spread = np.sqrt(np.var(a, 0) * np.sum(w_rows ** 2, 1))
    np.testing.assert_allclose(unit_scores(groups, params, "variance", calibration=cal)[gi], spread, rtol=1e-4)
    # obs: the first unit removed is the one whose removal the least-squares refit of the others repairs best
    errors = []
    c = np.zeros(len(groups), np.float32)
    c[gi] = 0.2  # one unit: the one ranked 0
    for u in range(5):
        order = [u] + [v for v in range(5) if v != u]
        ranked = groups.with_ranks([tuple(np.argsort(order)) if k == gi else g.rank for k, g in enumerate(groups)])
        errors.append(compensation_error(ranked, params, c, cal, prepare(ranked, cal, "lstsq"))["out/kernel"])
    obs_rank = np.asarray(rank(groups, params, "obs", calibration=cal)[gi].rank)
    assert int(np.argmin(obs_rank)) == int(np.argmin(errors))
    with pytest.raises(ValueError, match="needs a calibration"):
        unit_scores(groups, params, "obs")
    with pytest.raises(ValueError, match="unknown importance"):
        unit_scores(groups, params, "magic")


def test_bad_compensation_requests_are_refused():
    fn, params, groups, x, cal = _setup("concat")
    c = np.zeros(len(groups), np.float32)
    with pytest.raises(ValueError, match="unknown compensation"):
        prepare(groups, cal, "median")
    with pytest.raises(ValueError, match="needs a Calibration"):
        prepare(groups, None, "lstsq")
    with pytest.raises(ValueError, match="other unit ranks"):
        reranked = groups.with_ranks([tuple(reversed(g.rank)) for g in groups])
        compensate(reranked, params, c, prepare(groups, cal, "lstsq"))
    with pytest.raises(ValueError, match="same number"):
        calibrate(fn, params, x, x[:3])


def test_expand_inverts_compact():
    fn, params, groups, x, cal = _setup("conv_flatten")
    c = np.linspace(0.1, 0.7, len(groups)).astype(np.float32)
    small, _ = compact(groups, params, c)
    for a, b in zip(jax.tree.leaves(expand(groups, small, c)), jax.tree.leaves(masked_params(groups, params, c))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="the plan implies"):
        expand(groups, params, c)


def test_prefix_refit_equals_the_direct_ridge_solution():
    """A consumer reading one group is refit from the factor prepared once; it equals the ridge formula."""
    fn, params, groups, x, cal = _setup("conv_flatten")
    comp = prepare(groups, cal, "lstsq")
    i = comp.consumers.index(next(cn for cn in comp.consumers if cn.kernel == "fc/kernel"))
    assert comp.order[i] is not None  # one group: the prefix path
    c = np.zeros(len(groups), np.float32)
    c[groups.index("conv1")] = 0.6
    keep = np.asarray(comp.consumers[i].feature_keep(axis_keeps(groups, c)))
    cov = np.asarray(comp.cov[i], np.float64)
    w = np.asarray(params["params"]["fc"]["kernel"], np.float64)
    lam = 1e-3 * np.mean(np.diag(cov))
    k, r = np.flatnonzero(keep), np.flatnonzero(~keep)
    expected = w[k] + np.linalg.solve(cov[np.ix_(k, k)] + lam * np.eye(k.size), cov[np.ix_(k, r)] @ w[r])
    got = np.asarray(compensate(groups, params, c, comp)["params"]["fc"]["kernel"])[k]
    np.testing.assert_allclose(got, expected, rtol=1e-3, atol=1e-4)


def test_rank_can_keep_removed_units_first():
    fn, params, groups, x, cal = _setup("conv_flatten")
    c = np.zeros(len(groups), np.float32)
    c[groups.index("conv1")] = 0.4  # 2 of 5 channels
    gone = np.flatnonzero(np.asarray(groups["conv1"].rank) < 2)
    again = rank(groups, params, "activation", calibration=cal, removed_first=c)
    new = np.asarray(again["conv1"].rank)
    assert sorted(new[gone]) == [0, 1] and list(np.argsort(new[gone])) == list(np.argsort(np.asarray(groups["conv1"].rank)[gone]))
    fresh = np.asarray(rank(groups, params, "activation", calibration=cal)["conv1"].rank)
    rest = np.setdiff1d(np.arange(5), gone)
    assert list(np.argsort(new[rest])) == list(np.argsort(fresh[rest]))  # the others in the method's order


def test_told_closed_loop_compensated_and_compacted():
    """The real TOLD at toy size, traced through its 2-step latent rollout: every head (dynamics twice, reward,
    LayerNorm Q heads, pi) is calibrated and refit, and the compacted model is the compensated masked one."""
    _, fn, inputs = pm.build("toy_told")
    params = pm.init("toy_told")
    groups = find_groups(fn, params, *inputs)
    rng = np.random.default_rng(5)
    obs = jnp.asarray(rng.integers(0, 256, (64, 9, 9, 3)), jnp.uint8)
    actions = jnp.asarray(rng.uniform(-1, 1, (64, 2, 1)), jnp.float32)  # samples first, as calibrate wants

    def sample_first(p, o, a):
        return fn(p, o, jnp.swapaxes(a, 0, 1))

    cal = calibrate(sample_first, params, obs, actions, groups=groups, chunk=32)
    kernels = {c.kernel for c in cal.consumers}
    assert {"dynamics/Dense_0/kernel", "q1/Dense_1/kernel", "pi/Dense_0/kernel"} <= kernels
    assert cal.rows[cal.index("dynamics/Dense_0/kernel")] == 2 * 64  # applied twice per sample: both pooled
    comp = prepare(groups, cal, "lstsq")
    c = np.linspace(0.1, 0.6, len(groups)).astype(np.float32)
    small, widths = compact(groups, compensate(groups, params, c, comp), c)
    _, small_fn, _ = pm.build("toy_told", widths)
    expected = jax.jit(sample_first)(pruned_params(groups, params, c, comp), obs, actions)
    got = jax.jit(lambda p, o, a: small_fn(p, o, jnp.swapaxes(a, 0, 1)))(small, obs, actions)
    np.testing.assert_allclose(np.asarray(got), np.asarray(expected), rtol=0, atol=1e-5)
