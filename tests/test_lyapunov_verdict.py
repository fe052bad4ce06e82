"""The horizon-free verdict on hand-made traces, its statistics, and the back-off on a toy boundary."""

import math

import numpy as np
import pytest

from compact_jax.lyapunov.metrics import StabilityCriteria
from compact_jax.lyapunov.verdict import (VerdictConfig, clopper_pearson, episode_verdict, episodes_for_risk,
                                          local_spectral_radius, lower_bound, margin, margin_kicks, rate,
                                          same_rate_p, stable_at_risk)
from compact_jax.search.boundary import bisect

CRIT = StabilityCriteria(band=0.3, final=0.3, rise_tol=1.0, hold=20, v_scale=40.0)
CFG = VerdictConfig.default()
T = 125
L = CFG.length(T)
KICK = CFG.kick_step(T)


def _episode(settle=30, growth_after_kick=0.9, v_leaves_at=None, reward_per_step=8.0):
    """A swing-up that settles at ``settle``, holds, is kicked to 9° and then evolves as ``9° · growth^t``."""
    t = np.arange(L + 1)
    angle = np.where(t < settle, np.pi * (1 - t / settle), 0.001)
    after = t > KICK
    kicked = math.radians(9.0) * growth_after_kick ** np.maximum(t - KICK - 1, 0)
    angle = np.where(after, np.minimum(kicked, np.pi), angle)
    v = np.where(t < settle, 30.0 * (1 - t / settle) + 0.5, 0.05)
    v = np.where(after, np.minimum(40.0, 0.05 + 200 * angle ** 2), v)  # V reads the deviation
    if v_leaves_at is not None:
        v = np.where((t >= v_leaves_at) & ~after, 5.0, v)
    velocity = np.gradient(angle) / 0.16
    reward = np.where(np.abs(angle[1:]) < math.radians(8), reward_per_step, 0.0)
    return (v[None].astype(np.float32), angle[None].astype(np.float32), velocity[None].astype(np.float32),
            reward[None].astype(np.float32), np.zeros((1, L), bool))


def _verdict(*trace, finite_params=True):
    return {k: np.asarray(x)[0] for k, x in episode_verdict(*trace, CRIT, CFG, T, finite_params).items()}


def test_a_loop_that_settles_holds_and_absorbs_a_push_is_certified():
    m = _verdict(*_episode())
    assert m["certified"] and m["settled"] and m["contracts"] and m["contraction"] < 0.01


def test_a_slowly_diverging_loop_fails_although_it_settles_within_the_task():
    # growth 1.01 per step after the push: back inside 8° at first? no -- 9° grows; and with a push of 5° it would
    # stay in the band for ~50 steps: the contraction test, not the band, must catch it
    m = _verdict(*_episode(growth_after_kick=1.01))
    assert not m["certified"] and not m["contracts"] and m["contraction"] > 0.9
    quiet = list(_episode(growth_after_kick=1.01))
    t = np.arange(L + 1)
    small = math.radians(2.0) * 1.01 ** np.maximum(t - KICK - 1, 0)  # a 2° push: in the band to the end
    quiet[1] = np.where(t > KICK, small, quiet[1][0])[None].astype(np.float32)
    quiet[0] = np.where(t > KICK, 0.05, quiet[0][0])[None].astype(np.float32)  # V in the band all along
    m = _verdict(*quiet)
    assert m["settled"] is not None and m["v_recovered"] and m["angle_recovered"]
    assert not m["certified"] and not m["contracts"]  # it grew, so it is not stable, whatever the band says


def test_a_loop_that_leaves_the_band_during_the_hold_fails_both_verdict_and_truth():
    m = _verdict(*_episode(v_leaves_at=KICK - 30))
    assert not m["v_held"] and not m["certified"]


def test_non_finite_parameters_actions_or_a_loop_that_earns_nothing_are_never_certified():
    assert not _verdict(*_episode(), finite_params=False)["certified"]
    trace = list(_episode())
    trace[4] = trace[4].copy()
    trace[4][0, 40] = True  # the env refused a non-finite action once
    assert not _verdict(*trace)["certified"]
    trace = list(_episode())
    trace[0] = trace[0].copy()
    trace[0][0, 60] = np.nan
    assert not _verdict(*trace)["certified"]
    assert not _verdict(*_episode(reward_per_step=0.0))["certified"]


def test_clopper_pearson_and_the_risk_rule():
    assert clopper_pearson(0, 0) == (0.0, 1.0)
    low, high = clopper_pearson(20, 20)
    assert high == 1.0 and low == pytest.approx(0.025 ** (1 / 20))
    assert lower_bound(20, 20) == pytest.approx(0.05 ** (1 / 20))  # 20/20 allows a failure rate up to 13.9 %
    assert lower_bound(100, 100) == pytest.approx(0.9705, abs=1e-4)
    assert episodes_for_risk(0.05) == 59 and stable_at_risk(59, 59, 0.05) and not stable_at_risk(58, 58, 0.05)
    assert stable_at_risk(99, 100, 0.05) and not stable_at_risk(98, 100, 0.05)  # one failure in 100 is allowed
    r = rate(3, 4)
    assert r["rate"] == 0.75 and r["interval"][0] < 0.75 < r["interval"][1]
    with pytest.raises(ValueError):
        clopper_pearson(5, 4)


def test_fishers_exact_test_tells_two_rates_apart_only_on_evidence():
    # 5 of 5 against 0 of 5: the hypergeometric probability of the table and its mirror, 2 / C(10, 5)
    assert same_rate_p(5, 5, 0, 5) == pytest.approx(2 / math.comb(10, 5))
    assert same_rate_p(3, 5, 2, 5) == pytest.approx(1.0)  # a coin toss on both sides
    assert same_rate_p(3, 3, 0, 3) == pytest.approx(0.1)  # three draws a side can never reach 5 %
    assert same_rate_p(4, 4, 0, 4) < 0.05 and same_rate_p(1, 1, 0, 1) == pytest.approx(1.0)
    assert same_rate_p(0, 0, 3, 5) == 1.0
    with pytest.raises(ValueError):
        same_rate_p(6, 5, 0, 5)


def test_margin_is_the_largest_kick_below_which_everything_recovered():
    cfg = VerdictConfig(margin_kicks=(0.5, 1.0, 2.0), margin_starts=1)
    kicks = margin_kicks(cfg)
    assert sorted(kicks.tolist()) == [-2.0, -1.0, -0.5, 0.5, 1.0, 2.0]
    angle = np.zeros((kicks.size, 50))
    angle[np.abs(kicks) == 2.0, -5:] = 1.0  # the 2 rad/s pushes end far from upright
    assert margin(kicks, angle, 20)["kick"] == 1.0
    angle[0, -1] = 1.0  # one +0.5 push fails: no margin at all
    out = margin(kicks, angle, 20)
    assert out["kick"] == 0.0 and out["recovered_by_kick"]["0.5"] == 0.5
    angle[0, -1] = 0.0
    angle[np.abs(kicks) == 1.0, 10] = np.pi  # knocked over by 1 rad/s, swung up again: not a recovery
    assert margin(kicks, angle, 20)["kick"] == 0.5


def test_local_spectral_radius_recovers_a_known_linear_loop():
    rng = np.random.default_rng(0)
    a = np.array([[1.0, 0.16], [-0.3, 0.5]])
    for rho in (0.8, 1.01):
        scale = rho / max(abs(np.linalg.eigvals(a)))
        x = np.zeros((120, 2))
        x[0] = [0.1, 0.0]
        for t in range(119):
            x[t + 1] = scale * a @ x[t] + rng.normal(0, 1e-3, 2)
        radius = local_spectral_radius(x[:, 0], x[:, 1], lag=1, max_angle_deg=90, min_samples=20)
        assert radius == pytest.approx(rho, abs=0.02)
    assert local_spectral_radius(np.zeros(10), np.zeros(10), min_samples=20) == np.inf  # no evidence


def test_bisection_finds_a_known_boundary_within_the_resolution_and_never_above_it():
    for boundary in (0.05, 0.37, 0.81, 0.999):
        def probe(alpha, i):
            return alpha <= boundary, 0.6 * alpha  # sparsity along the segment; stable below the boundary

        best, probes = bisect(probe, s_fail=0.6, resolution=0.01)
        assert best <= boundary and 0.6 * (boundary - best) <= 0.01 + 1e-9
        assert all(passes == (a <= boundary) for a, passes, _ in probes) and len(probes) <= 7
    best, probes = bisect(lambda a, i: (False, 0.6 * a), s_fail=0.6, resolution=0.01)
    assert best == 0.0 and len(probes) >= 1  # nothing passes: the dense loop (alpha 0) is the answer


def test_verdict_config_is_checked():
    with pytest.raises(ValueError):
        VerdictConfig(kick=float("nan"))
    with pytest.raises(ValueError):
        VerdictConfig(risk=1.5)
    with pytest.raises(ValueError):
        VerdictConfig(recover_steps=10)
    assert CFG.length(125) == 300 and VerdictConfig.tiny().length(125) < 200
