"""Pendulum swing-up from pixels, simulated and rendered in MJX.

The physics follows dm_control's ``pendulum`` ``swingup`` task (Tassa et al., 2018): a 1 kg bob 0.5 m from a hinge
about the world y axis, hinge damping 0.1, gravity 9.81, a torque motor limited to ±1 N·m (against m·g·l ≈ 4.9 N·m,
so a swing-up needs several swings), timestep 0.02 s and 1000 physics steps (20 s) per episode. With an action
repeat of 8 an episode is 125 agent steps, as in the seed paper (COM-PACT, Table 1).

Observations are rendered in MJX itself: one ray per pixel through a fixed pinhole side camera (``mjx.ray``), 28×28
RGB, the last three frames stacked on channels -> ``(28, 28, 9)`` uint8, newest frame last.

The API is brax's / MuJoCo Playground's: ``reset(key) -> State``, ``step(state, action) -> State`` with ``State`` a
``flax.struct.dataclass`` holding ``data`` (the ``mjx.Data``), ``obs``, ``reward``, ``done``, ``metrics`` and ``info``.
Both are pure; jit and vmap them at the edge.

Actions are clipped to [-1, 1]. A non-finite action (NaN/inf) is not applied: that step leaves the physics
untouched, returns reward 0 and sets ``done = 1`` and ``info["invalid_action"] = 1``, so one bad controller in a
vmapped batch is flagged without poisoning the others. An action of the wrong shape raises ``ValueError`` at trace
time.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

# MuJoCo's integrators by our name: "euler" (semi-implicit, joint damping implicit) is MuJoCo's default and what
# dm_control's pendulum runs; "rk4" is the explicit Runge-Kutta the first agents were trained on.
INTEGRATORS = {"euler": "Euler", "rk4": "RK4"}

# Geom group 1 holds the render-only geoms (the physics geoms of dm_control are thinner than a pixel at 28×28).
_RENDER_GROUP = 1


@dataclasses.dataclass(frozen=True)
class PendulumConfig:
    """Task and rendering settings. ``default()`` is the dm_control swing-up of the seed paper."""

    timestep: float = 0.02
    action_repeat: int = 8
    episode_physics_steps: int = 1000
    damping: float = 0.1
    gravity: float = 9.81
    bob_mass: float = 1.0
    pole_length: float = 0.5
    torque_limit: float = 1.0
    upright_tolerance_deg: float = 8.0
    image_size: int = 28
    frame_stack: int = 3
    camera_distance: float = 2.2
    camera_fovy_deg: float = 34.0
    pole_render_radius: float = 0.06
    bob_render_radius: float = 0.09
    background_rgb: tuple[int, int, int] = (25, 30, 45)
    integrator: str = "euler"

    def __post_init__(self):
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"unknown integrator {self.integrator!r}; choose one of {list(INTEGRATORS)}")
        if self.episode_physics_steps % self.action_repeat:
            raise ValueError(
                f"episode_physics_steps={self.episode_physics_steps} is not a multiple of "
                f"action_repeat={self.action_repeat}"
            )
        if self.image_size < 8:
            raise ValueError(f"image_size={self.image_size} is too small to show the pendulum (need >= 8)")
        if self.frame_stack < 1:
            raise ValueError(f"frame_stack must be >= 1, got {self.frame_stack}")
        for name in ("bob_mass", "pole_length", "timestep", "gravity"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be finite and > 0, got {getattr(self, name)}")
        if not (math.isfinite(self.damping) and self.damping >= 0):
            raise ValueError(f"damping must be finite and >= 0, got {self.damping}")

    @classmethod
    def default(cls) -> "PendulumConfig":
        return cls()

    @property
    def episode_length(self) -> int:
        """Agent steps per episode (125 for 1000 physics steps at action repeat 8)."""
        return self.episode_physics_steps // self.action_repeat


def pendulum_xml(cfg: PendulumConfig) -> str:
    """The MJCF model: dm_control's pendulum physics plus render-only geoms in group 1."""
    return f"""
<mujoco model="pendulum_swingup">
  <option timestep="{cfg.timestep}" gravity="0 0 -{cfg.gravity}" integrator="{INTEGRATORS[cfg.integrator]}">
    <flag contact="disable"/>
  </option>
  <asset>
    <material name="pole" rgba="0.95 0.6 0.15 1"/>
    <material name="bob" rgba="0.9 0.2 0.25 1"/>
    <material name="hinge" rgba="0.6 0.65 0.7 1"/>
    <material name="physics" rgba="0.5 0.5 0.5 1"/>
  </asset>
  <worldbody>
    <camera name="side" pos="0 -{cfg.camera_distance} 0" xyaxes="1 0 0 0 0 1" fovy="{cfg.camera_fovy_deg}"/>
    <geom name="hinge_marker" type="sphere" size="0.04" material="hinge" group="{_RENDER_GROUP}"
          contype="0" conaffinity="0"/>
    <body name="pole" pos="0 0 0">
      <joint name="hinge" type="hinge" axis="0 1 0" damping="{cfg.damping}"/>
      <geom name="pole" type="capsule" fromto="0 0 0 0 0 {cfg.pole_length}" size="0.02" mass="0" material="physics"/>
      <geom name="mass" type="sphere" pos="0 0 {cfg.pole_length}" size="0.05" mass="{cfg.bob_mass}" material="physics"/>
      <geom name="pole_render" type="capsule" fromto="0 0 0 0 0 {cfg.pole_length}" size="{cfg.pole_render_radius}"
            mass="0" material="pole" group="{_RENDER_GROUP}" contype="0" conaffinity="0"/>
      <geom name="bob_render" type="sphere" pos="0 0 {cfg.pole_length}" size="{cfg.bob_render_radius}" mass="0"
            material="bob" group="{_RENDER_GROUP}" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="torque" joint="hinge" gear="1" ctrllimited="true"
           ctrlrange="-{cfg.torque_limit} {cfg.torque_limit}"/>
  </actuator>
</mujoco>
"""


@struct.dataclass
class State:
    """Environment state (MuJoCo Playground's ``mjx_env.State`` layout)."""

    data: mjx.Data
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict[str, jax.Array] = struct.field(default_factory=dict)
    info: dict[str, Any] = struct.field(default_factory=dict)


class PendulumSwingup:
    """dm_control pendulum swing-up in MJX, observed through 28×28 RGB frames rendered with ``mjx.ray``."""

    def __init__(self, config: PendulumConfig | None = None):
        self.config = cfg = config or PendulumConfig.default()
        self._mj_model = mujoco.MjModel.from_xml_string(pendulum_xml(cfg))
        self._mjx_model = mjx.put_model(self._mj_model, impl="jax")
        self._cos_tolerance = math.cos(math.radians(cfg.upright_tolerance_deg))
        self._cam_id = mujoco.mj_name2id(self._mj_model, mujoco.mjtObj.mjOBJ_CAMERA, "side")
        self._ray_dirs_cam = _pinhole_directions(cfg.image_size, cfg.camera_fovy_deg)
        self._palette = _palette(self._mj_model, cfg.background_rgb)
        self._geomgroup = tuple(int(g == _RENDER_GROUP) for g in range(mujoco.mjNGROUP))
        self._render_state = None  # render_state's jitted function, made on first use

    # -- brax / Playground Env contract -------------------------------------------------------------------------
    @property
    def observation_size(self) -> tuple[int, int, int]:
        s = self.config.image_size
        return (s, s, 3 * self.config.frame_stack)

    @property
    def action_size(self) -> int:
        return 1

    @property
    def episode_length(self) -> int:
        return self.config.episode_length

    @property
    def dt(self) -> float:
        """Seconds per agent step."""
        return self.config.timestep * self.config.action_repeat

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def mj_model(self) -> mujoco.MjModel:
        return self._mj_model

    @property
    def mjx_model(self) -> mjx.Model:
        return self._mjx_model

    @property
    def unwrapped(self) -> "PendulumSwingup":
        return self

    def reset(self, rng: jax.Array) -> State:
        """Start at a hinge angle uniform in [-π, π) (0 = upright) with zero velocity."""
        angle = jax.random.uniform(rng, (), minval=-jnp.pi, maxval=jnp.pi)
        return self.reset_to(angle, jnp.zeros(()))

    def reset_to(self, angle: jax.Array, angular_velocity: jax.Array) -> State:
        """Start from a given hinge angle (rad, 0 = upright) and angular velocity (rad/s)."""
        data = mjx.make_data(self._mjx_model)
        data = data.replace(
            qpos=jnp.reshape(jnp.asarray(angle, jnp.float32), (1,)),
            qvel=jnp.reshape(jnp.asarray(angular_velocity, jnp.float32), (1,)),
        )
        data = mjx.forward(self._mjx_model, data)
        frame = self.render(data)
        obs = jnp.concatenate([frame] * self.config.frame_stack, axis=-1)
        zero = jnp.zeros((), jnp.float32)
        info = {
            "step": jnp.zeros((), jnp.int32),
            "angle": wrap_angle(data.qpos[0]),
            "angular_velocity": data.qvel[0],
            "invalid_action": jnp.zeros((), jnp.int32),
        }
        return State(data=data, obs=obs, reward=zero, done=zero, metrics={"upright": zero}, info=info)

    def step(self, state: State, action: jax.Array) -> State:
        """Apply ``action`` (shape ``(1,)``, clipped to [-1, 1]) for ``action_repeat`` physics steps.

        The reward is the number of those physics steps that end with the pole within 8° of upright (0..8).
        """
        action = jnp.asarray(action)
        if action.shape != (self.action_size,):
            raise ValueError(
                f"PendulumSwingup.step expects an action of shape ({self.action_size},), got {action.shape}; "
                "vmap the step for a batch of environments"
            )
        valid = jnp.all(jnp.isfinite(action))
        ctrl = jnp.clip(jnp.where(valid, action, 0.0), -self.config.torque_limit, self.config.torque_limit)
        data = state.data.replace(ctrl=ctrl.astype(state.data.ctrl.dtype))

        def physics_step(d, _):
            d = mjx.step(self._mjx_model, d)
            return d, self.upright(d.qpos[0])

        stepped, upright = jax.lax.scan(physics_step, data, None, length=self.config.action_repeat)
        # mjx.step leaves geom poses one substep behind qpos: refresh them before rendering.
        stepped = mjx.kinematics(self._mjx_model, stepped)
        data = jax.tree.map(lambda new, old: jnp.where(valid, new, old), stepped, data)

        reward = jnp.where(valid, jnp.sum(upright), 0.0)
        frame = self.render(data)
        obs = jnp.concatenate([state.obs[..., 3:], frame], axis=-1)
        done = jnp.where(valid, state.done, 1.0)
        # Keep keys that wrappers (brax's EpisodeWrapper, AutoReset) put in ``info``.
        info = {
            **state.info,
            "step": state.info["step"] + 1,
            "angle": wrap_angle(data.qpos[0]),
            "angular_velocity": data.qvel[0],
            "invalid_action": jnp.maximum(state.info["invalid_action"], (~valid).astype(jnp.int32)),
        }
        metrics = {"upright": reward / self.config.action_repeat}
        return state.replace(data=data, obs=obs, reward=reward, done=done, metrics=metrics, info=info)

    # -- task pieces --------------------------------------------------------------------------------------------
    def upright(self, angle: jax.Array) -> jax.Array:
        """1.0 when the pole's vertical component cos(angle) is at least cos(8°), else 0.0."""
        return (jnp.cos(angle) >= self._cos_tolerance).astype(jnp.float32)

    def render(self, data: mjx.Data) -> jax.Array:
        """Render one ``(H, W, 3)`` uint8 frame from the side camera by casting one ray per pixel."""
        origin = data.cam_xpos[self._cam_id]
        dirs = self._ray_dirs_cam @ data.cam_xmat[self._cam_id].T
        cast = jax.vmap(lambda v: mjx.ray(self._mjx_model, data, origin, v, geomgroup=self._geomgroup)[1])
        geom_ids = cast(dirs)
        pixels = self._palette[geom_ids + 1]
        s = self.config.image_size
        return pixels.reshape(s, s, 3)

    def render_state(self, angle: float, angular_velocity: float = 0.0) -> jax.Array:
        """Convenience for analysis: the observation of a pendulum held at ``angle`` (frames all identical).
        Jitted once per env: run eagerly, the forward pass and the ray casting compile op by op (~20 s)."""
        if self._render_state is None:
            self._render_state = jax.jit(lambda a, w: self.reset_to(a, w).obs)
        return self._render_state(jnp.asarray(angle, jnp.float32), jnp.asarray(angular_velocity, jnp.float32))


def wrap_angle(angle: jax.Array) -> jax.Array:
    """Map an angle to [-π, π)."""
    return jnp.mod(angle + jnp.pi, 2 * jnp.pi) - jnp.pi


def _pinhole_directions(size: int, fovy_deg: float) -> jax.Array:
    """Unit ray directions, in the camera frame (looking along -z, y up), through each pixel centre (row-major)."""
    half = math.tan(math.radians(fovy_deg) / 2)
    centres = (np.arange(size) + 0.5) / size * 2 - 1
    u = centres[None, :] * half  # columns: left -> right
    v = -centres[:, None] * half  # rows: top -> bottom
    dirs = np.stack(np.broadcast_arrays(u, v, -np.ones_like(u * v)), axis=-1).reshape(-1, 3)
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    return jnp.asarray(dirs, jnp.float32)


def _palette(model: mujoco.MjModel, background: tuple[int, int, int]) -> jax.Array:
    """Colour table indexed by ``geom_id + 1`` (row 0 is the background, where no geom is hit)."""
    colours = [np.asarray(background, np.float64)]
    for g in range(model.ngeom):
        mat = model.geom_matid[g]
        rgba = model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[g]
        colours.append(np.round(255 * rgba[:3]))
    return jnp.asarray(np.stack(colours), jnp.uint8)
