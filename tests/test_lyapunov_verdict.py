"""The two-part verdict on hand-made traces, its statistics (Clopper–Pearson, Fisher, the sequential test's error
rates on Bernoulli draws of known rate), the margin and the bisection on a toy boundary."""

import math

import numpy as np
import pytest

from compact_jax.lyapunov.metrics import StabilityCriteria
from compact_jax.lyapunov.sequential import SequentialTest
from compact_jax.lyapunov.verdict import (PhysicalCriteria, VerdictConfig, clopper_pearson, decay_ratio,
                                          episode_verdict, episodes_for_risk, hold_floor, lower_bound, margin,
                                          margin_branch_kicks, margin_kept, rate, same_rate_p, stable_at_risk,
                                          summary)
from compact_jax.search.boundary import bisect

CRIT = StabilityCriteria(band=0.3, final=0.3, rise_tol=1.0, hold=20, v_scale=40.0)
PHYS = PhysicalCriteria(rms_deg=2.0, offset_deg=1.5, max_deg=5.0, speed=0.5, peak_deg=8.0, decay=0.5)
CFG = VerdictConfig.default()
T = 125
LT = CFG.trunk_length(T)
LB = CFG.branch_steps
DEG = math.radians(1.0)


def _episode(settle=30, jitter_deg=0.5, hold=lambda t: 0.0, local_growth=0.9, kick_recovers=True,
             reward_per_step=8.0, seed=0):
    """A swing-up that settles at ``settle`` and then balances with ±``jitter_deg`` of pixel-like jitter around
    ``hold(t)`` (degrees, t: steps since the task's end); branches: pushes in place of ±0.2 rad/s whose excursion of
    4° then evolves as ``growth^t`` (on top of the jitter), and a large kick that falls and swings up again (or does
    not, ``kick_recovers``). V reads the deviation from upright."""
    rng = np.random.default_rng(seed)
    t = np.arange(LT + 1)
    angle = np.where(t < settle, np.pi * (1 - t / settle), 0.0)
    held = t >= settle
    angle = np.where(held, np.radians(np.asarray([hold(max(s - T, 0)) for s in t]) +
                                      jitter_deg * np.sin(0.7 * t + rng.uniform(0, 6))), angle)
    v = np.where(t < settle, 30.0 * (1 - t / settle) + 0.5, 0.05)
    velocity = np.gradient(angle) / 0.16
    reward = np.where(np.abs(angle[1:]) < math.radians(8), reward_per_step, 0.0)
    bt = np.arange(LB + 1)
    branches = []
    for sign in (1.0, -1.0):
        push = sign * 4 * DEG * local_growth ** np.maximum(bt - 1, 0) * (bt > 0)
        branches.append(angle[-1] + push + np.radians(jitter_deg) * np.sin(0.9 * bt))
    fall = np.where((bt > 0) & (bt < 40), np.pi * np.sin(np.pi * bt / 40), 0.0)
    branches.append(fall + (0.0 if kick_recovers else np.where(bt >= 40, np.pi, 0.0)))
    ba = np.stack(branches)
    bv = np.where(np.abs(ba) < math.radians(6), 0.05, 20.0)
    trace = {"v": v, "angle": angle, "velocity": velocity, "reward": reward, "invalid": np.zeros(LT, bool),
             "branch_v": bv, "branch_angle": ba, "branch_velocity": np.gradient(ba, axis=-1) / 0.16,
             "branch_reward": np.zeros((3, LB)), "branch_invalid": np.zeros((3, LB), bool)}
    return {k: np.asarray(x, np.float32 if x.dtype != bool else bool)[None] for k, x in trace.items()}


def _verdict(trace, finite_params=True, config=CFG):
    return {k: np.asarray(x)[0] for k, x in episode_verdict(trace, CRIT, PHYS, config, T, finite_params).items()}


def test_a_loop_that_settles_holds_still_and_absorbs_pushes_passes_both_parts():
    m = _verdict(_episode())
    assert m["physical"] and m["lyapunov"] and m["gate"]
    assert m["rms_deg"] < 1.0 and m["offset_deg"] < 0.5 and m["decay"] < PHYS.decay and m["contraction"] < 0.5


def test_an_in_band_oscillation_fails_the_physical_part_though_v_sees_nothing():
    m = _verdict(_episode(jitter_deg=3.0))  # ±3°: inside V's band and the 8° task band
    assert not m["still"] and not m["physical"] and m["lyapunov"] and not m["gate"]
    assert m["rms_deg"] > PHYS.rms_deg


def test_an_offset_equilibrium_fails_the_physical_part():
    m = _verdict(_episode(hold=lambda s: 3.0, jitter_deg=0.2))  # still, 3° from upright
    assert m["offset_deg"] == pytest.approx(3.0, abs=0.2) and not m["still"] and not m["physical"]


def test_v_held_above_the_dense_level_fails_the_lyapunov_part_inside_the_band():
    # an offset that lifts V's mean over the hold to 0.2: under the band (0.3), above a held level of 0.1
    tr = _episode(hold=lambda s: 3.0, jitter_deg=0.2)
    tr["v"] = np.where(np.arange(LT + 1) > T, 0.2, tr["v"]).astype(np.float32)
    leveled = StabilityCriteria(band=0.3, final=0.3, rise_tol=1.0, hold=20, v_scale=40.0, level=0.1)
    m = {k: np.asarray(x)[0] for k, x in episode_verdict(tr, leveled, PHYS, CFG, T).items()}
    assert m["v_held"] and not m["v_level"] and not m["lyapunov"] and m["held_mean_v"] == pytest.approx(0.2)
    m = {k: np.asarray(x)[0] for k, x in episode_verdict(_episode(), leveled, PHYS, CFG, T).items()}
    assert m["v_level"] and m["lyapunov"]  # the dense-like loop sits at 0.05
    assert _verdict(tr)["v_level"]  # without a calibrated level (level = band) the band alone decides


def test_held_level_defaults_to_the_band_and_is_checked():
    assert StabilityCriteria(band=0.3, final=0.3).level == 0.3
    old = {k: v for k, v in CRIT.to_dict().items() if k != "level"}  # criteria calibrated before the level
    assert StabilityCriteria.from_dict(old).level == CRIT.band
    with pytest.raises(ValueError, match="level"):
        StabilityCriteria(band=0.3, final=0.3, level=0.5)
    with pytest.raises(ValueError, match="level"):
        StabilityCriteria(band=0.3, final=0.3, level=float("nan"))


def test_a_slow_divergence_in_the_hold_fails():
    # from 1° at the task's end, growing 1.005 per step: 1° -> 2.7° by the end of a 200-step hold, past the
    # calibrated offset; a drift that stays within the dense loop's own stillness is not told apart
    m = _verdict(_episode(hold=lambda s: 1.005 ** s, jitter_deg=0.2))
    assert m["offset_deg"] > PHYS.offset_deg and not m["still"] and not m["physical"]
    m = _verdict(_episode(hold=lambda s: 1.03 ** s, jitter_deg=0.2))  # out of the band within the hold
    assert not m["converges"] and not m["physical"]


def test_a_decaying_sub_margin_push_passes_and_a_growing_one_fails_the_local_test():
    assert _verdict(_episode(local_growth=0.9))["local"]
    m = _verdict(_episode(local_growth=1.01))  # the push's 4° grows: out of the band, not back
    assert not m["local"] and not m["physical"]
    m = _verdict(_episode(local_growth=1.0))  # in the band, but the push never decays
    assert not m["local"] and m["decay"] > PHYS.decay


def test_a_loop_that_does_not_return_after_the_large_kick_fails():
    m = _verdict(_episode(kick_recovers=False))
    assert not m["returns"] and not m["physical"] and not m["v_branches"] and not m["lyapunov"]


def test_non_finite_parameters_actions_states_or_no_return_fail_both_parts():
    for trace, kw in ((_episode(), {"finite_params": False}), (_episode(reward_per_step=0.0), {})):
        m = _verdict(trace, **kw)
        assert not m["physical"] and not m["lyapunov"]
    trace = _episode()
    trace["invalid"][0, 40] = True  # the env refused a non-finite action once
    assert not _verdict(trace)["physical"]
    trace = _episode()
    trace["branch_angle"][0, 1, 30] = np.nan
    m = _verdict(trace)
    assert not m["finite"] and not m["physical"] and not m["lyapunov"]


def test_the_criterion_picks_the_gate():
    trace = _episode(jitter_deg=3.0)  # physical fails, V passes
    assert _verdict(trace, config=CFG.replace(criterion="lyapunov"))["gate"]
    assert not _verdict(trace, config=CFG.replace(criterion="physical"))["gate"]
    s = summary({k: np.concatenate([v, v]) for k, v in episode_verdict(
        {k: np.concatenate([x, _episode()[k]]) for k, x in trace.items()}, CRIT, PHYS, CFG, T).items()})
    assert s["physical"]["k"] == 2 and s["lyapunov"]["k"] == 4 and s["v_rejects_physical"]["k"] == 0
    assert s["failed_tests"]["physical"]["still"] == 2


def test_decay_is_measured_above_the_loops_own_level():
    t = np.arange(LB + 1)
    floor = hold_floor(np.full(50, math.radians(2.0)), 20)  # the loop jitters up to 2°
    settled = np.where(t == 0, 0.0, math.radians(2.0) + math.radians(4.0) * 0.8 ** t)
    assert decay_ratio(settled, floor, 15) == pytest.approx(0.0, abs=1e-3)  # back at its own level
    stuck = np.where(t == 0, 0.0, math.radians(6.0))
    assert decay_ratio(stuck, floor, 15) == pytest.approx(1.0)
    assert decay_ratio(np.full(LB + 1, np.nan), floor, 15) == np.inf


def test_clopper_pearson_and_the_risk_rule():
    assert clopper_pearson(0, 0) == (0.0, 1.0)
    low, high = clopper_pearson(20, 20)
    assert high == 1.0 and low == pytest.approx(0.025 ** (1 / 20))
    assert lower_bound(20, 20) == pytest.approx(0.05 ** (1 / 20))  # 20/20 allows a failure rate up to 13.9 %
    assert lower_bound(100, 100) == pytest.approx(0.9705, abs=1e-4)
    assert episodes_for_risk(0.05) == 59 and stable_at_risk(59, 59, 0.05) and not stable_at_risk(58, 58, 0.05)
    r = rate(3, 4)
    assert r["rate"] == 0.75 and r["interval"][0] < 0.75 < r["interval"][1]
    with pytest.raises(ValueError):
        clopper_pearson(5, 4)


def test_fishers_exact_test_tells_two_rates_apart_only_on_evidence():
    # 5 of 5 against 0 of 5: the hypergeometric probability of the table and its mirror, 2 / C(10, 5)
    assert same_rate_p(5, 5, 0, 5) == pytest.approx(2 / math.comb(10, 5))
    assert same_rate_p(3, 5, 2, 5) == pytest.approx(1.0)  # a coin toss on both sides
    assert same_rate_p(3, 3, 0, 3) == pytest.approx(0.1)  # three draws a side can never reach 5 %
    assert same_rate_p(0, 0, 3, 5) == 1.0
    with pytest.raises(ValueError):
        same_rate_p(6, 5, 0, 5)


def test_the_sequential_test_keeps_its_error_rates_on_bernoulli_draws_of_known_rate():
    test = SequentialTest.at_risk(0.05, max_episodes=400)
    assert test.episodes_to_accept() == 114  # Wald's bound: ln(19) / ln(0.975 / 0.95)
    assert test.decide(np.ones(114, bool))["decision"] == "accept"
    assert test.decide(np.ones(113, bool))["decision"] is None
    assert test.decide([False] * 5)["decision"] == "reject" and test.decide([False] * 4)["decision"] is None
    rng = np.random.default_rng(0)
    n = 4000
    for p, exact in ((0.95, test.operating_characteristic(0.95)["accept"]),
                     (0.98, test.operating_characteristic(0.98)["accept"]),
                     (0.99, test.operating_characteristic(0.99)["accept"])):
        accepted = np.mean([test.decide(rng.random(400) < p)["decision"] == "accept" for _ in range(n)])
        assert accepted == pytest.approx(exact, abs=4 * math.sqrt(exact * (1 - exact) / n) + 1e-3)
    summary_ = test.summary()
    assert summary_["alpha_exact"] <= 0.05  # a 95 % controller is called stable at most 5 % of the time
    assert summary_["accept_at_0.99"] > 0.99 and summary_["accept_at_0.98"] > 0.85  # and a good one is not missed
    assert test.operating_characteristic(1.0)["expected_episodes"] == pytest.approx(114)
    fixed = sum(math.comb(100, f) * 0.02 ** f * 0.98 ** (100 - f) for f in range(2))  # "<= 1 failure in 100"
    assert summary_["accept_at_0.98"] > fixed + 0.4
    with pytest.raises(ValueError):
        SequentialTest.at_risk(0.05, max_episodes=100)  # cannot accept before it must stop
    with pytest.raises(ValueError):
        SequentialTest(0.9, 0.8)


def test_margin_is_the_largest_push_below_which_everything_recovered():
    cfg = VerdictConfig(margin_kicks=(0.5, 1.0, 2.0), margin_starts=2)
    kicks = margin_branch_kicks(cfg)
    assert kicks.tolist() == [0.5, 1.0, 2.0, -0.5, -1.0, -2.0]
    angle = np.zeros((2, kicks.size, 50))
    angle[:, np.abs(kicks) == 2.0, -5:] = 1.0  # the 2 rad/s pushes end far from upright
    out = margin(kicks, angle, 20)
    assert out["kick"] == 1.0 and out["episodes_per_size"] == 4 and out["by_kick"]["2"]["k"] == 0
    angle[0, 0, -1] = 1.0  # one +0.5 push fails: no margin at all
    out = margin(kicks, angle, 20)
    assert out["kick"] == 0.0 and out["recovered_by_kick"]["0.5"] == 0.75
    angle[0, 0, -1] = 0.0
    angle[:, np.abs(kicks) == 1.0, 10] = np.pi  # knocked over by 1 rad/s, swung up again: not a recovery
    assert margin(kicks, angle, 20)["kick"] == 0.5
    assert margin_kept({"kick": 0.3}, {"kick": 0.4}, 0.1) and not margin_kept({"kick": 0.2}, {"kick": 0.4}, 0.1)


def test_bisection_finds_a_known_boundary_within_the_resolution_and_never_above_it():
    for boundary in (0.05, 0.37, 0.81, 0.999):
        def probe(alpha, i):
            return alpha <= boundary, 0.6 * alpha  # sparsity along the segment; stable below the boundary

        best, probes = bisect(probe, s_fail=0.6, resolution=0.01)
        assert best <= boundary and 0.6 * (boundary - best) <= 0.01 + 1e-9
        assert all(passes == (a <= boundary) for a, passes, _ in probes) and len(probes) <= 7
    best, probes = bisect(lambda a, i: (False, 0.6 * a), s_fail=0.6, resolution=0.01)
    assert best == 0.0 and len(probes) >= 1  # nothing passes: the dense loop (alpha 0) is the answer


def test_verdict_config_and_criteria_are_checked():
    for bad in ({"kick": float("nan")}, {"risk": 1.5}, {"branch_steps": 10}, {"criterion": "vibes"},
                {"hold_window": 500}, {"margin_kicks": (0.5, 0.2)}, {"hold_steps": True}):
        with pytest.raises(ValueError):
            VerdictConfig(**bad)
    for bad in ({"rms_deg": float("inf")}, {"decay": -0.1}, {"speed": "1"}, {"rms_deg": 0.0}):
        with pytest.raises(ValueError):
            PhysicalCriteria(**bad)
    with pytest.raises(ValueError):
        StabilityCriteria(band=float("inf"), final=float("inf"))
    assert CFG.steps(125) == 125 + 200 + 3 * 75 and VerdictConfig.tiny().steps(125) == 125 + 12 + 3 * 75
