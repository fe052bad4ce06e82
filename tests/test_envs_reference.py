"""Reference loops (envs.reference) in the real MJX env: each fails, or holds, the way it is built to."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from compact_jax.envs import PendulumConfig, PendulumSwingup
from compact_jax.envs.hinge import HingeDynamics
from compact_jax.envs.reference import (REFERENCE_KINDS, hang, make_reference, oscillate, placement_gain, spin,
                                        unstable)
from compact_jax.envs.rollout import episode

CFG = PendulumConfig.default()
BOTTOM = math.pi
LENGTH = 400  # one episode length for the whole file: one compilation per controller


@pytest.fixture(scope="module")
def env():
    return PendulumSwingup(CFG)


def _rollouts(env, act, carries, starts, seed=0):
    """Angles (degrees, per step) of a batch of episodes from ``reset_to(angle, velocity)``, one jit per ``act``."""
    angles = jnp.asarray([a for a, _ in starts], jnp.float32)
    velocities = jnp.asarray([v for _, v in starts], jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(starts))

    def run(carry, key, angle, velocity):
        trace = episode(env, act, carry, key, initial_state=env.reset_to(angle, velocity), length=LENGTH)[1]
        return trace["angle"]

    if carries is not None:
        carries = jax.tree.map(lambda *x: jnp.stack(x), *carries)
    return np.rad2deg(np.asarray(jax.jit(jax.vmap(run))(carries, keys, angles, velocities)))


def _first_in_band(angle_deg):
    inside = np.abs(angle_deg) < CFG.upright_tolerance_deg
    assert inside.any(), f"never within {CFG.upright_tolerance_deg}°: closest {np.abs(angle_deg).min():.1f}°"
    return int(np.argmax(inside))


# the unstable / oscillate loops share one act: one compiled batch for all their cases
LATCHED = {
    "unstable 1.05 near upright": (lambda: unstable(CFG, 1.05), (0.02, 0.0)),
    "unstable 0.8 near upright": (lambda: unstable(CFG, 0.8), (0.02, 0.0)),
    "unstable 1.02 from bottom": (lambda: unstable(CFG, 1.02), (BOTTOM, 0.0)),
    "oscillate 15 from bottom": (lambda: oscillate(CFG, 15.0), (BOTTOM, 0.0)),
    "oscillate 4 from bottom": (lambda: oscillate(CFG, 4.0), (BOTTOM, 0.0)),
    "oscillate 0 from bottom": (lambda: oscillate(CFG, 0.0), (BOTTOM, 0.0)),
}


@pytest.fixture(scope="module")
def latched(env):
    built = [make() for make, _ in LATCHED.values()]
    acts = {id(act) for act, _ in built}
    assert len(acts) == 1, "unstable and oscillate should share one act (one compiled loop)"
    angles = _rollouts(env, built[0][0], [carry for _, carry in built], [start for _, start in LATCHED.values()])
    return dict(zip(LATCHED, angles))


@pytest.mark.parametrize("poles", [(1.05, 0.5), (0.8, 0.5), (1.02, -0.3), (0.4 + 0.3j, 0.4 - 0.3j)])
def test_placement_gain_places_the_closed_loop_poles(poles):
    ad, bd = HingeDynamics.from_config(CFG).linearised_agent_step()
    gain = placement_gain(CFG, poles)
    assert gain.shape == (2,) and np.all(np.isreal(gain))
    eig = np.linalg.eigvals(ad - bd @ gain[None, :])
    np.testing.assert_allclose(np.sort_complex(eig), np.sort_complex(np.asarray(poles, complex)), atol=1e-6)
    # the open loop is unstable at upright (an eigenvalue > 1), so this is a real change of the dynamics
    assert np.max(np.abs(np.linalg.eigvals(ad))) > 1.5


def test_unstable_carries_the_placed_gain():
    _, carry = unstable(CFG, 1.05, other_pole=0.2)
    np.testing.assert_allclose(np.asarray(carry.gain), placement_gain(CFG, (1.05, 0.2)), rtol=1e-6)
    assert not bool(carry.latched)


def test_diverging_placement_falls_and_converging_one_holds(latched):
    # same start, same noise: only rho differs, so both directions of the construction are checked
    diverging, converging = latched["unstable 1.05 near upright"], latched["unstable 0.8 near upright"]
    assert np.any(np.abs(diverging[:300]) > 30.0), np.abs(diverging[:300]).max()
    assert np.all(np.abs(converging[:300]) < CFG.upright_tolerance_deg), np.abs(converging[:300]).max()


def test_unstable_from_bottom_arrives_then_leaves(latched):
    angle = latched["unstable 1.02 from bottom"]
    enter = _first_in_band(angle)
    assert enter < 100  # the scripted swing-up brings it
    after = np.abs(angle[enter:]) >= CFG.upright_tolerance_deg
    assert after.any(), "unstable(1.02) never left the band"
    leave = enter + int(np.argmax(after))
    assert leave - enter > 5, "left at once: the rho-mode should grow slowly, not throw the pole out"
    assert leave < LENGTH


def test_hang_never_nears_upright(env):
    act, carry = hang(CFG)
    angles = _rollouts(env, act, None if carry is None else [carry] * 2, [(BOTTOM, 0.0), (2.0, 0.0)])
    assert np.all(np.abs(angles[:, :300]) > 90.0), np.abs(angles).min(axis=1)


def test_spin_keeps_turning_over_the_top(env):
    act, carry = spin(CFG)
    angles = _rollouts(env, act, [carry] * 2, [(BOTTOM, 0.0), (2.0, 0.0)])
    turned = np.unwrap(np.deg2rad(angles[:, :300]), axis=1)
    # > 2 full turns in 300 steps, and still turning at the end (it never catches)
    assert np.all(np.ptp(turned, axis=1) > 4 * np.pi), np.ptp(turned, axis=1)
    assert np.all(np.ptp(turned[:, 200:], axis=1) > 2 * np.pi), np.ptp(turned[:, 200:], axis=1)


def test_oscillate_leaves_the_band_and_zero_amplitude_settles(latched):
    wide, narrow, still = (latched[f"oscillate {a} from bottom"] for a in (15, 4, 0))
    enter = _first_in_band(wide)
    assert np.sum(np.abs(wide[enter:]) > 12.0) >= 5
    # 4° commanded: swings out of the band again and again but is never lost (the motor can sustain ≈ 10.4°)
    enter = _first_in_band(narrow)
    inside = np.abs(narrow[enter:]) < CFG.upright_tolerance_deg
    assert np.sum(np.diff(inside.astype(int)) == -1) >= 5
    assert np.all(np.abs(narrow[enter:]) < 12.0)
    # 0°: the scripted catch, settled within the band for good
    enter = _first_in_band(still)
    assert np.all(np.abs(still[enter:]) < CFG.upright_tolerance_deg)
    assert np.abs(still[-50:]).max() < 1.0


def test_make_reference_builds_each_kind():
    assert REFERENCE_KINDS == ("hang", "spin", "unstable", "unstable_retry", "oscillate", "bias")
    for kind, value in (("hang", None), ("spin", None), ("unstable", 1.02), ("unstable_retry", 1.01),
                        ("oscillate", "12"), ("bias", -3)):
        act, _ = make_reference(kind, value, CFG)
        assert callable(act)
    _, carry = make_reference("unstable", "1.05", CFG)
    np.testing.assert_allclose(np.asarray(carry.gain), placement_gain(CFG, (1.05, 0.5)), rtol=1e-6)
    _, carry = make_reference("oscillate", 12, CFG)
    assert float(carry.amplitude) == pytest.approx(math.radians(12), rel=1e-6)


@pytest.mark.parametrize("kind, value, match", [
    ("wobble", None, "unknown reference"),
    ("unstable", None, "needs a value"),
    ("unstable", 0.0, "rho must be > 0"),
    ("unstable", -1.0, "rho must be > 0"),
    ("unstable", float("nan"), "rho must be finite"),
    ("unstable", float("inf"), "rho must be finite"),
    ("unstable", "fast", "rho must be a number"),
    ("oscillate", -1.0, "amplitude must be >= 0"),
    ("oscillate", float("inf"), "amplitude must be finite"),
    ("oscillate", None, "needs a value"),
    ("hang", 1.0, "takes no value"),
    ("spin", 2.0, "takes no value"),
])
def test_make_reference_rejects_bad_input(kind, value, match):
    with pytest.raises(ValueError, match=match):
        make_reference(kind, value, CFG)


def test_constructors_reject_bad_settings():
    with pytest.raises(ValueError, match="noise_deg"):
        unstable(CFG, 1.02, noise_deg=-0.1)
    with pytest.raises(ValueError, match="other_pole"):
        unstable(CFG, 1.02, other_pole=float("nan"))
    with pytest.raises(ValueError, match="period_steps"):
        oscillate(CFG, 5.0, period_steps=2)
    with pytest.raises(ValueError, match="energy_mgl"):
        spin(CFG, energy_mgl=0.0)
    with pytest.raises(ValueError, match="poles"):
        placement_gain(CFG, (0.5,))
    with pytest.raises(ValueError, match="conjugate"):
        placement_gain(CFG, (0.5 + 0.1j, 0.5))
