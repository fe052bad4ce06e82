"""Training data for the pendulum's Lyapunov function: the dense closed loop's latents and its cost to go.

Episodes start from the task's random starts (angle uniform, at rest) and from perturbed states (a random angle
and velocity, then a few steps of random torque, so the frame stack shows the motion), run a controller in closed
loop — the dense agent (``"policy"`` or ``"plan"``) or the scripted swing-up — and keep the latents of the dense
reference encoder with the true state (hinge angle and velocity). ``pendulum_labels`` turns the true state into
``LyapunovData``: the stage cost ``SettleCost`` of every step and its sum to the end, the dense loop's cost to go,
which V learns (``compact_jax.lyapunov.train``). Collect episodes longer than the task's 125 steps, so the cost to go
of the steps that are judged is not cut short.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp

from compact_jax.envs.pendulum import PendulumSwingup
from compact_jax.envs.rollout import feedback
from compact_jax.envs.scripted import ScriptedController
from compact_jax.lyapunov.closed_loop import encode, make_controller, trace_episode
from compact_jax.lyapunov.train import LyapunovData, cost_to_go
from compact_jax.tdmpc.config import ModelConfig, TDMPCConfig
from compact_jax.tdmpc.controller import CONTROLLERS

DATA_CONTROLLERS = (*CONTROLLERS, "scripted")


@dataclasses.dataclass(frozen=True)
class SettleCost:
    """The stage cost of a pendulum state, ``c = min(1, ‖(a, b)‖)`` with ``a = (|θ| − θ₀)₊ / (θ₁ − θ₀)`` and
    ``b = (|ω| − ω₀)₊ / (ω₁ − ω₀)``: one per step outside the neighbourhood ``|θ| ≤ θ₁, |ω| ≤ ω₁`` of upright (so the
    cost to go counts the steps the loop still needs to get there), 0 in the dead zone ``|θ| ≤ θ₀, |ω| ≤ ω₀`` that a
    balancing pole jitters in, linear in between.

    Defaults, from the dense policy balancing after it settled (320 episodes, 200 steps): |θ| ≤ 6.6° and |ω| ≤ 0.58
    rad/s on every step (99th percentiles 3.7° and 0.42 rad/s), so the dead zone (6°, 0.6 rad/s) holds the jitter
    and the neighbourhood (12°, 1.5 rad/s) is the issue's "small stated neighbourhood of upright".
    """

    angle_deadzone_deg: float = 6.0
    angle_full_deg: float = 12.0
    velocity_deadzone: float = 0.6
    velocity_full: float = 1.5

    def __post_init__(self):
        if not 0 <= self.angle_deadzone_deg < self.angle_full_deg:
            raise ValueError(f"need 0 <= angle_deadzone_deg < angle_full_deg, got {self.angle_deadzone_deg}, "
                             f"{self.angle_full_deg}")
        if not 0 <= self.velocity_deadzone < self.velocity_full:
            raise ValueError(f"need 0 <= velocity_deadzone < velocity_full, got {self.velocity_deadzone}, "
                             f"{self.velocity_full}")

    def __call__(self, angle: jax.Array, velocity: jax.Array) -> jax.Array:
        """``c(θ, ω)`` elementwise; ``angle`` in rad (0 = upright), ``velocity`` in rad/s."""
        a0, a1 = math.radians(self.angle_deadzone_deg), math.radians(self.angle_full_deg)
        a = jnp.maximum(jnp.abs(angle) - a0, 0.0) / (a1 - a0)
        b = jnp.maximum(jnp.abs(velocity) - self.velocity_deadzone, 0.0) / (self.velocity_full - self.velocity_deadzone)
        return jnp.minimum(1.0, jnp.sqrt(a**2 + b**2))

    def inside(self, angle: jax.Array, velocity: jax.Array) -> jax.Array:
        """Whether the state is in the neighbourhood ``|θ| ≤ θ₁, |ω| ≤ ω₁``."""
        return (jnp.abs(angle) <= math.radians(self.angle_full_deg)) & (jnp.abs(velocity) <= self.velocity_full)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def equilibrium_latents(env: PendulumSwingup, ref_params, model_cfg: ModelConfig) -> tuple[jax.Array, jax.Array]:
    """``(z*, z_down)``: reference latents of the pendulum at rest upright (the equilibrium) and hanging down, each
    from three identical frames."""
    obs = jax.jit(jax.vmap(lambda angle: env.reset_to(angle, jnp.zeros(())).obs))(jnp.array([0.0, math.pi]))
    z = encode(model_cfg, ref_params, obs)
    return z[0], z[1]


def training_starts(key: jax.Array, num_episodes: int, perturb_steps: int = 3, max_velocity: float = 10.0,
                    perturbed_fraction: float = 0.5) -> dict[str, jax.Array]:
    """Starts of ``num_episodes`` episodes: ``{"angle" (N,), "velocity" (N,), "torques" (N, perturb_steps)}``.

    The first ``1 − perturbed_fraction`` are the task's random starts (angle uniform in [-π, π), at rest, no torque);
    the others start at a random angle and a velocity uniform in ``[-max_velocity, max_velocity]`` (the swing-up
    reaches ≈ 9 rad/s at the bottom) and get ``perturb_steps`` steps of random torque (uniform in [-1, 1]) before the
    controller takes over, so they start moving with a frame stack that shows it.
    """
    if num_episodes < 2:
        raise ValueError(f"need at least 2 training episodes, got {num_episodes}")
    if perturb_steps < 0:
        raise ValueError(f"perturb_steps must be >= 0, got {perturb_steps}")
    if not 0 <= perturbed_fraction <= 1:
        raise ValueError(f"perturbed_fraction must be in [0, 1], got {perturbed_fraction}")
    k_angle, k_velocity, k_torque = jax.random.split(key, 3)
    plain = num_episodes - int(round(perturbed_fraction * num_episodes))
    angle = jax.random.uniform(k_angle, (num_episodes,), minval=-jnp.pi, maxval=jnp.pi)
    velocity = jax.random.uniform(k_velocity, (num_episodes,), minval=-max_velocity, maxval=max_velocity)
    torques = jax.random.uniform(k_torque, (num_episodes, perturb_steps), minval=-1.0, maxval=1.0)
    return {"angle": angle, "velocity": velocity.at[:plain].set(0.0), "torques": torques.at[:plain].set(0.0)}


@partial(jax.jit, static_argnames=("env", "cfg", "controller", "length"))
def collect_latent_episodes(
    ref_params,
    ctrl_params,
    starts: dict[str, jax.Array],
    key: jax.Array,
    *,
    env: PendulumSwingup,
    cfg: TDMPCConfig,
    controller: str,
    length: int | None = None,
) -> dict[str, jax.Array]:
    """Closed-loop episodes from ``starts`` (``training_starts``): ``{"z": (N, T+1, d), "angle", "velocity":
    (N, T+1), "reward": (N, T)}`` with ``z`` the latents of the reference encoder ``ref_params``.

    Episode ``i`` starts at ``angle[i]`` with ``velocity[i]``; unless ``torques[i]`` is all zero those torques are
    applied first (one per agent step) and the episode starts from where they leave the pendulum. ``controller``:
    ``"policy"`` / ``"plan"`` (the agent ``ctrl_params`` as that controller, see ``closed_loop.make_controller``) or
    ``"scripted"`` (the energy-pumping + LQR swing-up of ``compact_jax.envs.scripted``; ``ctrl_params`` unused).
    """
    if controller == "scripted":
        act, carry = feedback(ScriptedController(env.config)), None
    elif controller in CONTROLLERS:
        act, carry = make_controller(ctrl_params, cfg, controller)
    else:
        raise ValueError(f"unknown data controller {controller!r}; choose one of {DATA_CONTROLLERS}")

    def features(state):
        return {"z": encode(cfg.model, ref_params, state.obs), "angle": state.info["angle"],
                "velocity": state.info["angular_velocity"]}

    def one(angle, velocity, torques, k):
        rest = env.reset_to(angle, velocity)
        pushed = jax.lax.scan(lambda s, a: (env.step(s, a[None]), None), rest, torques)[0]
        start = jax.tree.map(lambda p, r: jnp.where(jnp.any(torques != 0.0), p, r), pushed, rest)
        stacked, reward = trace_episode(env, act, carry, start, k, features, length)
        return {**stacked, "reward": reward}

    return jax.vmap(one)(starts["angle"], starts["velocity"], starts["torques"],
                         jax.random.split(key, starts["angle"].shape[0]))


def pendulum_labels(z: jax.Array, angle: jax.Array, velocity: jax.Array, cost: SettleCost = SettleCost(),
                    hold: int = 25) -> LyapunovData:
    """``LyapunovData`` from latents ``(N, T+1, d)`` and the true state ``angle``, ``velocity`` ``(N, T+1)``.

    An episode *settles* when its last ``hold`` states are all in the cost's dead zone (``cost == 0``): its cost to
    go ``J_t = Σ_{k≥t} c(x_k)`` is then complete (what follows is the balancing jitter, cost 0) and becomes the
    target of every step, with the decrease and Bellman terms on all its steps. An episode that does not settle
    within its length gives only lower bounds (its partial cost to go: the true one is larger).
    """
    angle, velocity = jnp.asarray(angle), jnp.asarray(velocity)
    if angle.ndim != 2 or jnp.shape(z)[:2] != angle.shape or velocity.shape != angle.shape:
        raise ValueError(f"need z (N, T+1, d), angle and velocity (N, T+1), got {jnp.shape(z)}, {angle.shape}, "
                         f"{velocity.shape}")
    n, t1 = angle.shape
    if not 1 <= hold < t1:
        raise ValueError(f"hold must be in [1, {t1 - 1}] for episodes of {t1} states, got {hold}")
    c = cost(angle, velocity)
    to_go = cost_to_go(c)
    settled = jnp.all(c[:, t1 - hold:] == 0.0, axis=1)
    return LyapunovData(
        z=jnp.asarray(z, jnp.float32),
        cost=c[:, :-1],
        decrease=jnp.broadcast_to(settled[:, None], (n, t1 - 1)),
        target=jnp.where(settled[:, None], to_go, jnp.nan),
        lower=jnp.where(settled[:, None], 0.0, to_go),
        weight=jnp.ones((n, t1 - 1), jnp.float32),
    )
