"""A state-based scripted swing-up controller: the baseline, and the proof that the task is solvable at ±1 N·m.

Far from upright it pumps energy (Åström & Furuta, 2000): ``u = k·θ̇·(E* − E)``, saturated, with
``E = ½Iθ̇² + mgl(cos θ − 1)`` so that the upright rest state has ``E* = 0``. Near upright it switches to a discrete-time
LQR designed on the linearisation about upright, discretised with a zero-order hold over one agent step
(action repeat × timestep = 0.16 s), because the torque is held that long.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from compact_jax.envs.pendulum import PendulumConfig, State


@dataclasses.dataclass(frozen=True)
class ScriptedConfig:
    """Gains of the energy-pumping + LQR controller."""

    pump_gain: float = 20.0
    catch_angle_deg: float = 15.0
    lqr_q: tuple[float, float] = (10.0, 1.0)
    lqr_r: float = 1.0

    @classmethod
    def default(cls) -> "ScriptedConfig":
        return cls()


class ScriptedController:
    """``controller(state) -> action`` of shape (1,), pure and jit/vmap-friendly; reads ``state.info``."""

    def __init__(self, env_config: PendulumConfig | None = None, config: ScriptedConfig | None = None):
        self.env_config = env = env_config or PendulumConfig.default()
        self.config = cfg = config or ScriptedConfig.default()
        mass, length = 1.0, 0.5
        # Bob as a point mass plus its own sphere inertia (radius 0.05 m), as in the MJCF.
        self.inertia = mass * length**2 + 0.4 * mass * 0.05**2
        self.mgl = mass * env.gravity * length
        a = np.array([[0.0, 1.0], [self.mgl / self.inertia, -env.damping / self.inertia]])
        b = np.array([[0.0], [1.0 / self.inertia]])
        ad, bd = _zero_order_hold(a, b, env.timestep * env.action_repeat)
        q = np.diag(cfg.lqr_q)
        p = scipy.linalg.solve_discrete_are(ad, bd, q, np.array([[cfg.lqr_r]]))
        self.lqr_gain = np.linalg.solve(cfg.lqr_r + bd.T @ p @ bd, bd.T @ p @ ad).ravel()

    def __call__(self, state: State) -> jax.Array:
        return self.action(state.info["angle"], state.info["angular_velocity"])

    def action(self, angle: jax.Array, angular_velocity: jax.Array) -> jax.Array:
        limit = self.env_config.torque_limit
        energy = 0.5 * self.inertia * angular_velocity**2 + self.mgl * (jnp.cos(angle) - 1.0)
        pump = jnp.clip(self.config.pump_gain * angular_velocity * (0.0 - energy), -limit, limit)
        k = jnp.asarray(self.lqr_gain, jnp.float32)
        catch = jnp.clip(-(k[0] * angle + k[1] * angular_velocity), -limit, limit)
        near = jnp.abs(angle) < jnp.deg2rad(self.config.catch_angle_deg)
        return jnp.reshape(jnp.where(near, catch, pump), (1,))


def _zero_order_hold(a: np.ndarray, b: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of ``ẋ = Ax + Bu`` with ``u`` held for ``h`` seconds."""
    n, m = b.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = a, b
    e = scipy.linalg.expm(block * h)
    return e[:n, :n], e[:n, n:]
