"""The stability verdict on hand-made V traces: decay into the band, a bump, a creep, a fall, an oscillation, noise
in the band, batching, and its calibration and validation statistics."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from compact_jax.lyapunov.metrics import (
    StabilityCriteria,
    accepting_set_tightness,
    aggregate,
    angle_metrics,
    calibrate_criteria,
    episode_metrics,
    spearman_v_vs_steps_to_settle,
    stability_metrics,
    steps_to_settle,
    to_python,
)

CRIT = StabilityCriteria(band=0.5, final=0.4, rise_tol=0.3, hold=20, v_scale=40.0)
T = 100


def _approach(v0=30.0, steps=30):
    """V falling by one per step (a cost to go) to 0, then at 0."""
    return np.maximum(v0 - np.arange(T + 1, dtype=np.float32) * v0 / steps, 0.0)


def _metrics(v, criteria=CRIT):
    return jax.tree.map(np.asarray, episode_metrics(jnp.asarray(v, jnp.float32), criteria))


def test_decrease_into_the_band_is_stable():
    v = _approach()
    m = _metrics(v)
    assert m["violations"] == 0 and m["sum_increase"] == 0.0 and m["max_rise"] == 0.0
    assert m["monotone"] and m["settled"] and m["stable"]
    assert m["settle_step"] == int(np.argmax(v <= 0.5))
    np.testing.assert_allclose(m["v0"], 30.0)
    np.testing.assert_allclose(m["final_v"], 0.0)


def test_noise_inside_the_band_is_not_a_violation():
    v = _approach()
    rng = np.random.default_rng(0)
    v[40:] = rng.uniform(0.0, 0.5, T - 39)  # jitter up to the band's edge, rises of up to 0.5 > rise_tol
    m = _metrics(v)
    assert m["violations"] == 0 and m["stable"]


def test_one_bump_above_the_band_is_one_violation():
    v = _approach()
    v[10] = v[9] + 1.0  # up by 1 > rise_tol, then back on the decrease
    m = _metrics(v)
    assert m["violations"] == 1 and not m["monotone"] and not m["stable"]
    np.testing.assert_allclose(m["max_rise"], 1.0, rtol=1e-5)
    np.testing.assert_allclose(m["sum_increase"], 1.0 / 40.0, rtol=1e-5)
    assert m["settled"]  # it still ends in the band: only the rise makes it unstable


def test_a_rise_below_the_tolerance_is_allowed():
    v = _approach()
    v[10] = v[9] + 0.25
    m = _metrics(v)
    assert m["violations"] == 0 and m["stable"]


def test_slow_creep_is_not_monotone_though_no_step_violates():
    v = _approach()
    v[10:21] = v[10] + 0.1 * np.arange(11)  # ten rises of 0.1 each, 1.0 in all
    v[21:] = np.maximum(v[20] - np.arange(1, T - 19) * 1.0, 0.0)
    m = _metrics(v)
    assert m["violations"] == 0
    np.testing.assert_allclose(m["max_rise"], 1.0, rtol=1e-4)
    assert not m["monotone"] and not m["stable"]


def test_leaving_the_band_after_entering_it_is_unstable():
    """A pole that balances, then falls and is caught again: V leaves the band by more than the tolerance."""
    v = _approach()
    v[50:55] = [0.8, 2.0, 4.0, 2.0, 0.8]
    m = _metrics(v)
    assert not m["stable"] and m["violations"] >= 2 and m["settled"]


def test_a_fall_at_the_end_never_settles():
    v = _approach()
    v[-10:] = 2.0 ** np.arange(10)  # drop:T late in the episode: the pole falls away from upright
    m = _metrics(v)
    assert not m["settled"] and not m["stable"] and m["settle_step"] == T + 1


def test_settling_too_late_or_ending_above_final_is_unstable():
    v = _approach(v0=30.0, steps=T - 5)  # in the band only for the last few steps (< hold)
    assert not _metrics(v)["settled"] and not _metrics(v)["stable"]
    v = _approach()
    v[-1] = 0.45  # in the band but above final
    m = _metrics(v)
    assert m["settled"] and not m["stable"]


def test_oscillation_never_settles():
    t = np.arange(T + 1)
    v = (10.0 + 5.0 * np.cos(2 * np.pi * t / 8)).astype(np.float32)
    m = _metrics(v)
    assert m["violations"] == int(np.sum(np.diff(v) > CRIT.rise_tol))
    assert not m["settled"] and not m["monotone"] and not m["stable"]


def test_nan_is_a_violation():
    v = _approach()
    v[7] = np.nan
    m = _metrics(v)
    assert m["violations"] == 2 and not m["stable"]


def test_batched_population_metrics_equal_per_episode_and_jit():
    rng = np.random.default_rng(0)
    v = _approach()[None, None] * rng.uniform(0.5, 1.5, (3, 4, 1)).astype(np.float32)
    v = v + rng.uniform(0, 1.0, v.shape).astype(np.float32) * (v > 1)  # some episodes get rises
    angle = rng.uniform(-0.1, 0.1, size=(3, 4, T + 1)).astype(np.float32)
    angle[0, 0, -1] = 1.0  # one episode ends off upright
    reward = np.ones((3, 4, T), np.float32)
    batched = jax.jit(lambda v, a, r: stability_metrics(v, a, r, criteria=CRIT))(v, angle, reward)
    vmapped = jax.vmap(lambda v: episode_metrics(v, CRIT))(jnp.asarray(v))
    for p in range(3):
        for k in range(4):
            for name, value in _metrics(v[p, k]).items():
                np.testing.assert_allclose(batched["per_episode"][name][p, k], value, rtol=1e-6)
                np.testing.assert_allclose(vmapped[name][p, k], value, rtol=1e-6)
    agg = jax.tree.map(np.asarray, batched["aggregate"])
    pe = jax.tree.map(np.asarray, batched["per_episode"])
    np.testing.assert_array_equal(agg["violations"], pe["violations"].sum(-1))
    np.testing.assert_allclose(agg["stable_fraction"], pe["stable"].mean(-1))
    np.testing.assert_array_equal(agg["all_stable"], pe["stable"].all(-1))
    np.testing.assert_allclose(agg["return_mean"], T)
    assert agg["angle_settled_fraction"][0] == 0.75 and agg["angle_settled_fraction"][1] == 1.0
    json_ready = to_python(batched["aggregate"])
    assert isinstance(json_ready["violations"], list) and isinstance(json_ready["all_stable"][0], bool)


def test_angle_truth_and_steps_to_settle():
    angle = np.zeros((2, T + 1), np.float32)
    angle[0, :10] = np.linspace(3.0, 0.1, 10)  # within 8° from step 9 on (0.1 rad ≈ 5.7°)
    angle[1] = 1.0  # never upright
    m = jax.tree.map(np.asarray, angle_metrics(jnp.asarray(angle)))
    assert m["angle_settle_step"].tolist() == [9, T + 1]
    assert m["angle_settled"].tolist() == [True, False]
    remaining, settled = steps_to_settle(angle)
    assert remaining[0, :11].tolist() == [9, 8, 7, 6, 5, 4, 3, 2, 1, 0, 0] and settled.tolist() == [True, False]
    agg = to_python(aggregate({**episode_metrics(jnp.ones((2, T + 1)), CRIT), **m}))
    assert agg["settle_step_mean"] is None and agg["angle_settle_step_mean"] == 9.0


def test_spearman_is_one_for_a_graded_v_and_low_for_a_step():
    rng = np.random.default_rng(1)
    starts = rng.integers(5, 40, 16)
    angle = np.zeros((16, T + 1), np.float32)
    for k, s in enumerate(starts):
        angle[k, :s] = np.linspace(3.0, 0.2, s)
    remaining, _ = steps_to_settle(angle)
    graded = remaining * 1.3 + 0.01 * rng.random(remaining.shape)  # a cost to go, per-episode noise aside
    assert spearman_v_vs_steps_to_settle(graded, angle) > 0.99
    step = np.where(remaining > 0, 1.0, 0.0) + 0.01 * rng.random(remaining.shape)  # "not there yet" only
    assert spearman_v_vs_steps_to_settle(step, angle) < 0.9


def test_accepting_set_tightness_counts_states_in_the_band():
    v = np.array([0.1, 0.2, 0.4, 0.6, 30.0])
    angle = np.radians([1.0, 5.0, 20.0, 2.0, 180.0])
    velocity = np.array([0.1, 2.0, 0.0, 0.0, 0.0])
    t = accepting_set_tightness(v, angle, velocity, CRIT)
    assert t["accepted_states"] == 3 and t["outside_states"] == 2
    np.testing.assert_allclose(t["inside_fraction"], 1 / 3)
    np.testing.assert_allclose(t["accepted_max_angle_deg"], 20.0)


def test_calibration_takes_the_noise_floor_and_the_largest_rise_of_the_dense_split():
    rng = np.random.default_rng(2)
    n = 50
    v = np.stack([_approach(v0=rng.uniform(5, 40), steps=rng.integers(10, 40)) for _ in range(n)])
    t = np.arange(T + 1)
    settle = np.argmax(v <= 0.0, axis=1)
    angle = np.where(t[None] < settle[:, None], 1.0, 0.02).astype(np.float32)
    v = v + np.where(v > 0, 0.0, rng.uniform(0, 0.2, v.shape))  # balancing noise floor up to 0.2
    v[3, 5] = v[3, 4] + 0.7  # one bump in one episode, above the band
    criteria, info = calibrate_criteria(v, angle, v_still=np.array([0.05, 0.25]), v_hanging=42.0)
    assert criteria.band == pytest.approx(0.25)  # the still pole's V is above the loop's noise here
    assert criteria.final == criteria.band and criteria.v_scale == 42.0
    assert criteria.rise_tol == pytest.approx(0.7, abs=1e-5)
    v[0, -5] = 0.4  # the loop's own noise floor above the still pole's
    assert calibrate_criteria(v, angle, np.array([0.05, 0.25]), 42.0)[0].band == pytest.approx(0.4)
    v[0, -5] = 0.1
    assert info["settled_episodes"] == n and info["quantile"] == 1.0 and info["false_rejection_bound"] == 1 / (n + 1)
    assert bool(np.all(np.asarray(episode_metrics(v.astype(np.float32), criteria)["stable"])))


def test_calibration_at_a_quantile_ignores_one_outlier_and_states_its_false_rejections():
    rng = np.random.default_rng(3)
    n = 199
    v = np.stack([_approach(v0=rng.uniform(5, 40), steps=rng.integers(10, 40)) for _ in range(n)])
    t = np.arange(T + 1)
    angle = np.where(t[None] < np.argmax(v <= 0.0, axis=1)[:, None], 1.0, 0.02).astype(np.float32)
    v = v + np.where(v > 0, 0.0, rng.uniform(0, 0.2, v.shape))
    v[7, 5] = v[7, 4] + 6.0  # one outlier setback: the maximum would let every such setback pass
    at_max = calibrate_criteria(v, angle, np.array([0.05]), 42.0)[0]
    criteria, info = calibrate_criteria(v, angle, np.array([0.05]), 42.0, quantile=0.99)
    assert at_max.rise_tol == pytest.approx(6.0, abs=1e-4) and criteria.rise_tol < 1.0
    assert info["rise_false_rejections"] == 1 and info["false_rejection_bound"] == pytest.approx(2 / 200)
    assert not bool(np.asarray(episode_metrics(v[7].astype(np.float32), criteria)["stable"]))
    with pytest.raises(ValueError, match="quantile"):
        calibrate_criteria(v, angle, np.array([0.05]), 42.0, quantile=1.5)
    # the held level: the quantile of each settled episode's mean V over its last steps, never above the band
    leveled, info = calibrate_criteria(v, angle, np.array([0.05]), 42.0, quantile=0.99, level_window=20)
    held = v[:, -20:].mean(axis=1)
    assert leveled.level == pytest.approx(np.sort(held)[math.ceil(0.99 * (n + 1)) - 1])
    assert leveled.level < leveled.band and info["level_false_rejections"] == int(np.sum(held > leveled.level))
    assert criteria.level == criteria.band  # without a window, no level beyond the band


def test_criteria_are_validated_and_round_trip():
    with pytest.raises(ValueError, match="band"):
        StabilityCriteria(band=0.0)
    with pytest.raises(ValueError, match="final"):
        StabilityCriteria(band=0.5, final=0.6)
    with pytest.raises(ValueError, match="rise_tol"):
        StabilityCriteria(rise_tol=-1.0)
    with pytest.raises(ValueError, match="not a StabilityCriteria"):
        StabilityCriteria.from_dict({"band": 1.0})
    assert StabilityCriteria.from_dict(CRIT.to_dict()) == CRIT
    with pytest.raises(ValueError, match="at least 2 steps"):
        episode_metrics(jnp.ones((3, 1)))
