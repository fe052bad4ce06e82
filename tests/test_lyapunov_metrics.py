"""Stability metrics on hand-made V sequences: monotone decay, one bump, slow creep, oscillation, batching."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from compact_jax.lyapunov.metrics import (
    StabilityCriteria,
    aggregate,
    angle_metrics,
    episode_metrics,
    stability_metrics,
    to_python,
)

CRIT = StabilityCriteria(tol=0.01, settle_frac=0.01, final_frac=0.01, v0_floor=0.05)
T = 60


def _decay(v0=2.0, rate=0.8):
    return v0 * rate ** np.arange(T + 1, dtype=np.float32)


def _metrics(v):
    return jax.tree.map(np.asarray, episode_metrics(jnp.asarray(v, jnp.float32), CRIT))


def test_monotone_decay_to_zero_is_stable():
    v = _decay()
    m = _metrics(v)
    first_below = int(np.argmax(v / v[0] < 0.01))  # 0.8^t < 0.01 from t = 21 on
    assert first_below == 21
    assert m["violations"] == 0 and m["sum_increase"] == 0.0 and m["max_rise"] == 0.0
    assert m["monotone"] and m["settled"] and m["stable"]
    assert m["settle_step"] == first_below
    np.testing.assert_allclose(m["final_v"], 0.8**T, rtol=1e-4)
    np.testing.assert_allclose(m["v0"], 2.0)


def test_one_bump_is_one_violation():
    v = _decay()
    v[10] = v[9] + 0.1 * v[0]  # up by 10 % of V_0, then back on the decay
    m = _metrics(v)
    assert m["violations"] == 1
    np.testing.assert_allclose(m["sum_increase"], 0.1, rtol=1e-5)
    np.testing.assert_allclose(m["max_rise"], 0.1, rtol=1e-5)
    assert not m["monotone"] and not m["stable"]
    assert m["settled"] and m["settle_step"] == 21


def test_slow_creep_below_tol_is_not_a_violation_but_not_monotone():
    v = _decay()
    v[20:31] = v[20] + 0.005 * v[0] * np.arange(11)  # ten increases of 0.5 % of V_0 each
    v[31:] = v[20] * 0.5 ** np.arange(1, T - 29)
    m = _metrics(v)
    assert m["violations"] == 0
    np.testing.assert_allclose(m["max_rise"], 0.05, rtol=1e-4)
    np.testing.assert_allclose(m["sum_increase"], 0.05, rtol=1e-4)
    assert not m["monotone"] and not m["stable"]


def test_oscillation_never_settles():
    t = np.arange(T + 1)
    v = (1.0 + 0.5 * np.cos(2 * np.pi * t / 8)).astype(np.float32)  # period 8: four increasing steps per period
    m = _metrics(v)
    ratio = v / v[0]
    assert m["violations"] == int(np.sum(np.diff(ratio) > 0.01))
    assert m["violations"] >= 4 * (T // 8) - 1
    assert not m["settled"] and m["settle_step"] == T + 1
    assert not m["monotone"] and not m["stable"]
    np.testing.assert_allclose(m["final_v"], ratio[-1], rtol=1e-6)


def test_near_equilibrium_start_is_judged_against_the_floor_and_nan_is_a_violation():
    v = _decay(v0=1e-3)  # starts almost at equilibrium: V_ref = v0_floor = 0.05
    v[5] += 1e-4  # 0.2 % of V_ref: tolerated, though 10 % of V_0
    m = _metrics(v)
    assert m["violations"] == 0 and m["settled"] and m["stable"]
    v[7] = np.nan
    m = _metrics(v)
    assert m["violations"] == 2 and not m["stable"]


def test_batched_population_metrics_equal_per_episode_and_jit():
    rng = np.random.default_rng(0)
    v = np.abs(rng.normal(size=(3, 4, T + 1))).astype(np.float32) * _decay()[None, None]
    angle = rng.uniform(-0.1, 0.1, size=(3, 4, T + 1)).astype(np.float32)
    angle[0, 0, -1] = 1.0  # one episode ends off upright
    reward = np.ones((3, 4, T), np.float32)
    batched = jax.jit(lambda v, a, r: stability_metrics(v, a, r, criteria=CRIT))(v, angle, reward)
    vmapped = jax.vmap(lambda v: episode_metrics(v, CRIT))(jnp.asarray(v))
    for p in range(3):
        for k in range(4):
            single = _metrics(v[p, k])
            for name, value in single.items():
                np.testing.assert_allclose(batched["per_episode"][name][p, k], value, rtol=1e-6)
                np.testing.assert_allclose(vmapped[name][p, k], value, rtol=1e-6)
    agg = jax.tree.map(np.asarray, batched["aggregate"])
    pe = jax.tree.map(np.asarray, batched["per_episode"])
    assert agg["violations"].shape == (3,)
    np.testing.assert_array_equal(agg["violations"], pe["violations"].sum(-1))
    np.testing.assert_allclose(agg["stable_fraction"], pe["stable"].mean(-1))
    np.testing.assert_array_equal(agg["all_stable"], pe["stable"].all(-1))
    np.testing.assert_allclose(agg["return_mean"], T)
    assert agg["angle_settled_fraction"][0] == 0.75 and agg["angle_settled_fraction"][1] == 1.0
    json_ready = to_python(batched["aggregate"])
    assert isinstance(json_ready["violations"], list) and isinstance(json_ready["all_stable"][0], bool)


def test_angle_truth_and_aggregate_of_unsettled_episodes():
    angle = np.zeros((2, T + 1), np.float32)
    angle[0, :10] = np.linspace(3.0, 0.1, 10)  # within 8° from step 9 on (0.1 rad ≈ 5.7°)
    angle[1] = 1.0  # never upright
    m = jax.tree.map(np.asarray, angle_metrics(jnp.asarray(angle)))
    assert m["angle_settle_step"].tolist() == [9, T + 1]
    assert m["angle_settled"].tolist() == [True, False]
    agg = to_python(aggregate({**episode_metrics(jnp.ones((2, T + 1)), CRIT), **m}))
    assert agg["settle_step_mean"] is None and agg["angle_settle_step_mean"] == 9.0


def test_criteria_are_validated():
    with pytest.raises(ValueError, match="tol"):
        StabilityCriteria(tol=0.0)
    with pytest.raises(ValueError, match="v0_floor"):
        StabilityCriteria(v0_floor=-1.0)
    with pytest.raises(ValueError, match="at least 2 steps"):
        episode_metrics(jnp.ones((3, 1)))
