"""Scripted reference loops on the true state, built to fail (or pass) the stability verdict on purpose.

The trained agent alone cannot show that the verdict is able to say "unstable": these loops, acting on the true
state, have answers known by construction.

- ``hang``: zero torque; the pole stays down.
- ``spin``: the scripted lookahead energy regulation (``envs.scripted``) toward ``energy_mgl·mgl`` *above* the upright
  rest state instead of zero, so the pole keeps going over the top and is never caught.
- ``unstable``: the scripted swing-up until the pole first enters the upright band, then a linear feedback
  ``u = −K·x̂`` on the angle read with noise, with K placed so that the loop at upright has the eigenvalues
  ``{rho, other_pole}`` per agent step: ``rho > 1`` diverges slowly (it arrives, then leaves), ``rho < 1`` holds.
- ``unstable_retry``: ``unstable`` whose latch lets go once the pole is more than ``RETRY_DEG`` from upright, so the
  swing-up runs again and catches it again (weakly unstable, yet it keeps coming back: a loop that passes any test
  of "it returns" and must fail the local ones).
- ``bias``: the scripted swing-up until in the band, then the scripted LQR about an offset equilibrium ``offset_deg``
  from upright with the torque that holds the pole still there (a constant bias torque): it settles, still, at
  the offset.
- ``oscillate``: the scripted swing-up until in the band, then the scripted LQR tracking a sine of ``amplitude_deg``
  around upright. Feedback on the error alone (no feed-forward) amplifies the reference: the pole swings about 2.6×
  the commanded amplitude at the default 25-step period (the static gain is K₀/(K₀ − mgl) ≈ 2.8). And ±τ_max can
  sustain a swing of at most τ_max/(I·ω² + mgl) ≈ 10.4° at that period (asin(τ_max/mgl) ≈ 11.8° held still): past it
  gravity wins whatever the torque. So, on the default pendulum, 3° stays in the band, 3.5-4° leaves it every half
  period and comes back (9-10.4°), and 5° or more (12° and 15° included) leaves it once and falls.

Each constructor returns ``(act, carry)`` in ``envs.rollout``'s Controller form. The settings travel in the carry
(arrays) and ``act`` is one function per env config and kind, so one jitted loop serves every value and the loop
vmaps over stacked carries (``unstable`` and ``oscillate`` even share theirs).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from compact_jax.envs.hinge import HingeDynamics
from compact_jax.envs.pendulum import PendulumConfig, State
from compact_jax.envs.rollout import Controller
from compact_jax.envs.scripted import ScriptedController

REFERENCE_KINDS = ("hang", "spin", "unstable", "unstable_retry", "oscillate", "bias")
RETRY_DEG = 30.0  # unstable_retry: the latch lets go beyond this angle from upright


def _finite(name: str, value: float) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return value


@dataclasses.dataclass(frozen=True)
class SpinSettings:
    """Energy to hold, in units of mgl above the upright rest state (> 0: the pole passes over the top)."""

    energy_mgl: float = 2.0

    def __post_init__(self):
        if _finite("energy_mgl", self.energy_mgl) <= 0:
            raise ValueError(f"energy_mgl must be > 0 (above the upright rest state), got {self.energy_mgl}")


@dataclasses.dataclass(frozen=True)
class UnstableSettings:
    """Closed-loop eigenvalues at upright per agent step, and the std of the angle's read noise (degrees)."""

    rho: float
    noise_deg: float = 0.5
    other_pole: float = 0.5

    def __post_init__(self):
        if _finite("rho", self.rho) <= 0:
            raise ValueError(f"rho must be > 0, got {self.rho}")
        _finite("other_pole", self.other_pole)
        if _finite("noise_deg", self.noise_deg) < 0:
            raise ValueError(f"noise_deg must be >= 0, got {self.noise_deg}")


@dataclasses.dataclass(frozen=True)
class OscillateSettings:
    """Sine reference around upright tracked after the latch: amplitude (degrees) and period (agent steps)."""

    amplitude_deg: float
    period_steps: int = 25

    def __post_init__(self):
        if _finite("amplitude", self.amplitude_deg) < 0:
            raise ValueError(f"amplitude must be >= 0 degrees, got {self.amplitude_deg}")
        # at 1 or 2 steps per period the sine sampled at whole steps is identically zero
        if isinstance(self.period_steps, bool) or not isinstance(self.period_steps, (int, np.integer)) \
                or self.period_steps < 3:
            raise ValueError(f"period_steps must be an integer >= 3, got {self.period_steps!r}")


class LatchCarry(NamedTuple):
    """Carry of ``unstable``, ``unstable_retry``, ``oscillate`` and ``bias``: the post-latch law's settings, then
    the latch itself.

    After the latch ``u = feedforward − gain·(x̂ − x_ref)``, ``x̂ = (angle + noise_std·N(0, 1), angular_velocity)``,
    ``x_ref = (offset + amplitude·sin(2π·t/period), its derivative)`` with t the agent steps since ``latch_step``;
    the latch lets go (the swing-up resumes) once ``|angle| > release``.
    """

    gain: jax.Array        # (2,) float32
    noise_std: jax.Array   # rad
    amplitude: jax.Array   # rad
    period: jax.Array      # agent steps
    offset: jax.Array      # rad: the equilibrium the law holds
    feedforward: jax.Array  # N·m: the torque that holds the pole still at the offset
    release: jax.Array     # rad: the latch lets go beyond this angle (inf: never)
    latched: jax.Array     # bool: entered the upright band once (never cleared)
    latch_step: jax.Array  # int32: state.info["step"] at the latch (0 until then)


def placement_gain(env_config: PendulumConfig | None, poles: Sequence[complex]) -> np.ndarray:
    """K (shape (2,)) with eig(Ad − Bd·K) = ``poles`` for one agent step's Jacobians at upright (Ackermann)."""
    ad, bd = HingeDynamics.from_config(env_config or PendulumConfig.default()).linearised_agent_step()
    poles = np.asarray(poles, np.complex128).ravel()
    if poles.shape != (2,) or not np.all(np.isfinite(poles)):
        raise ValueError(f"need 2 finite poles for the 2-state hinge, got {poles.tolist()}")
    coeffs = np.poly(poles)
    if np.max(np.abs(coeffs.imag)) > 1e-12:
        raise ValueError(f"poles must be real or a conjugate pair, got {poles.tolist()}")
    coeffs = coeffs.real
    phi = ad @ ad + coeffs[1] * ad + coeffs[2] * np.eye(2)  # the desired characteristic polynomial at Ad
    controllability = np.hstack([bd, ad @ bd])
    return (np.array([0.0, 1.0]) @ np.linalg.solve(controllability, phi)).ravel()


def lqr_gain(env_config: PendulumConfig | None = None) -> np.ndarray:
    """The scripted controller's discrete LQR gain (shape (2,)), which ``oscillate`` tracks with."""
    return np.asarray(ScriptedController(env_config or PendulumConfig.default()).lqr_gain)


# -- the controllers' act functions, one per env config (PendulumConfig is frozen, so hashable) ------------------
@functools.lru_cache(maxsize=None)
def _hang_act(env_config: PendulumConfig) -> Controller:
    del env_config

    def act(carry, state: State, key):
        del state, key
        return jnp.zeros((1,), jnp.float32), carry

    return act


@functools.lru_cache(maxsize=None)
def _spin_act(env_config: PendulumConfig) -> Controller:
    scripted = ScriptedController(env_config)

    def act(target_energy, state: State, key):
        """Of the scripted pump torques, the one whose agent step ends closest to ``target_energy`` (J)."""
        del key
        torques = jnp.asarray(scripted.pump_torques, jnp.float32)
        angle, velocity, _ = scripted.dynamics.agent_step(state.info["angle"], state.info["angular_velocity"],
                                                          torques)
        best = jnp.argmin(jnp.abs(scripted.energy(angle, velocity) - target_energy))
        return jnp.reshape(torques[best], (1,)), target_energy

    return act


@functools.lru_cache(maxsize=None)
def _latched_act(env_config: PendulumConfig) -> Controller:
    scripted = ScriptedController(env_config)
    band = math.radians(env_config.upright_tolerance_deg)
    limit = scripted.dynamics.torque_limit
    dt = env_config.timestep * env_config.action_repeat

    def act(carry: LatchCarry, state: State, key):
        angle, velocity, step = state.info["angle"], state.info["angular_velocity"], state.info["step"]
        held = carry.latched & (jnp.abs(angle) <= carry.release)
        enter = ~held & (jnp.abs(angle) < band)
        latched = held | enter
        latch_step = jnp.where(enter, step, carry.latch_step).astype(jnp.int32)
        phase = 2 * jnp.pi * (step - latch_step).astype(jnp.float32) / carry.period
        ref_angle = carry.offset + carry.amplitude * jnp.sin(phase)
        ref_velocity = carry.amplitude * (2 * jnp.pi / carry.period) / dt * jnp.cos(phase)
        read = angle + carry.noise_std * jax.random.normal(key, (), jnp.float32)
        hold = jnp.clip(carry.feedforward - (carry.gain[0] * (read - ref_angle) + carry.gain[1] * (velocity - ref_velocity)),
                        -limit, limit)
        swing = scripted.action(angle, velocity)[0]
        action = jnp.reshape(jnp.where(latched, hold, swing), (1,))
        return action, carry._replace(latched=latched, latch_step=latch_step)

    return act


def _latch_carry(gain, noise_deg: float, amplitude_deg: float, period_steps: float, offset_deg: float = 0.0,
                 feedforward: float = 0.0, release_deg: float = math.inf) -> LatchCarry:
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return LatchCarry(gain=f32(gain), noise_std=f32(math.radians(noise_deg)), amplitude=f32(math.radians(
        amplitude_deg)), period=f32(period_steps), offset=f32(math.radians(offset_deg)), feedforward=f32(feedforward),
        release=f32(math.radians(release_deg)), latched=jnp.zeros((), bool), latch_step=jnp.zeros((), jnp.int32))


# -- constructors: (act, initial carry) -------------------------------------------------------------------------
def hang(env_config: PendulumConfig | None = None) -> tuple[Controller, Any]:
    """Zero torque always: the pole never comes near upright from the bottom."""
    return _hang_act(env_config or PendulumConfig.default()), None


def spin(env_config: PendulumConfig | None = None, energy_mgl: float = 2.0) -> tuple[Controller, Any]:
    """Lookahead energy regulation toward ``energy_mgl·mgl`` above upright rest: keeps rotating, never catches.

    With the dm_control pendulum the motor cannot outpace the damping at 2·mgl; the energy then settles where they
    balance, still above zero, so the pole still passes over the top every turn.
    """
    env_config = env_config or PendulumConfig.default()
    settings = SpinSettings(energy_mgl)
    mgl = HingeDynamics.from_config(env_config).mgl
    return _spin_act(env_config), jnp.asarray(settings.energy_mgl * mgl, jnp.float32)


def unstable(env_config: PendulumConfig | None, rho: float, noise_deg: float = 0.5,
             other_pole: float = 0.5, retry: bool = False) -> tuple[Controller, LatchCarry]:
    """Scripted swing-up, then from the first step in the upright band ``u = −K·x̂`` with eig(Ad − Bd·K) =
    {rho, other_pole}: near upright the loop grows by ``rho`` per agent step (noise keeps exciting that mode).
    ``retry``: the latch lets go beyond ``RETRY_DEG`` and the swing-up catches the pole again (``unstable_retry``)."""
    env_config = env_config or PendulumConfig.default()
    s = UnstableSettings(rho, noise_deg, other_pole)
    gain = placement_gain(env_config, (s.rho, s.other_pole))
    return _latched_act(env_config), _latch_carry(gain, s.noise_deg, 0.0, 25,
                                                  release_deg=RETRY_DEG if retry else math.inf)


def bias(env_config: PendulumConfig | None, offset_deg: float) -> tuple[Controller, LatchCarry]:
    """Scripted swing-up, then the scripted LQR about ``offset_deg`` from upright plus the constant torque that holds
    the pole still there, ``u_b = −mgl·sin(offset)/gear``: an equilibrium at the offset, reached and held still."""
    env_config = env_config or PendulumConfig.default()
    offset = _finite("offset", offset_deg)
    if abs(offset) >= 90.0:
        raise ValueError(f"offset must be within 90 degrees of upright, got {offset_deg}")
    dyn = HingeDynamics.from_config(env_config)
    feedforward = -dyn.mgl * math.sin(math.radians(offset)) / dyn.gear
    return _latched_act(env_config), _latch_carry(lqr_gain(env_config), 0.0, 0.0, 25, offset_deg=offset,
                                                  feedforward=feedforward)


def oscillate(env_config: PendulumConfig | None, amplitude_deg: float,
              period_steps: int = 25) -> tuple[Controller, LatchCarry]:
    """Scripted swing-up, then the scripted LQR on the error to ``amplitude·sin(2π(t − t_latch)/period)`` (degrees).

    ``oscillate(0)`` acts as the scripted controller while the pole stays in its catch zone. The pole swings ≈ 2.6×
    the commanded amplitude and cannot be held past ≈ 10.4° (module docstring): 3.5-4° leaves the band repeatedly
    and returns, 5° and more falls.
    """
    env_config = env_config or PendulumConfig.default()
    s = OscillateSettings(amplitude_deg, period_steps)
    return _latched_act(env_config), _latch_carry(lqr_gain(env_config), 0.0, s.amplitude_deg, s.period_steps)


def make_reference(kind: str, value: Any = None,
                   env_config: PendulumConfig | None = None) -> tuple[Controller, Any]:
    """``(act, carry)`` of a reference by name: ``value`` is RHO for ``unstable`` and ``unstable_retry``, DEG for
    ``oscillate`` and ``bias``, and None for ``hang`` and ``spin`` (a number or a numeric string, as a command line
    gives it)."""
    if kind not in REFERENCE_KINDS:
        raise ValueError(f"unknown reference {kind!r}; choose one of {list(REFERENCE_KINDS)}")
    if kind in ("hang", "spin"):
        if value is not None:
            raise ValueError(f"reference {kind!r} takes no value, got {value!r}")
        return hang(env_config) if kind == "hang" else spin(env_config)
    if value is None:
        raise ValueError(f"reference {kind!r} needs a value ({'RHO' if kind.startswith('unstable') else 'DEG'})")
    if kind in ("unstable", "unstable_retry"):
        return unstable(env_config, rho=_finite("rho", value), retry=kind == "unstable_retry")
    if kind == "bias":
        return bias(env_config, offset_deg=_finite("offset", value))
    return oscillate(env_config, amplitude_deg=_finite("amplitude", value))
