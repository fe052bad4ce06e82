"""Training the neural Lyapunov function on closed-loop latent trajectories (COM-PACT, Sec. "Performance
Evaluation Function"; losses after Chang et al. 2019 and the discrete-time hinge of Wu et al. 2023).

Data: episodes ``z_0 … z_T`` of latents of the dense reference encoder along closed-loop trajectories, with three
masks saying where each loss applies (``LyapunovData``). For the pendulum ``pendulum_labels`` derives them from the
hinge angle: an episode whose pole ends within 8° of upright for good "moves toward equilibrium" up to that
settling step.

Loss (``lyapunov_loss``), V positive definite with V(z*) = 0 by construction (``model.LyapunovNet``):

- decrease, on the steps toward equilibrium: ``max(0, V(z_{t+1}) − (1 − α) V(z_t)) / V_ref`` with the episode's
  ``V_ref = max(V(z_0), v0_floor)`` (held constant), i.e. the hinge in the units the metrics judge ΔV in;
- equilibrium region: ``V(z)`` on the settled states, pulled to 0;
- far region: ``max(0, far_level − V(z)) / far_level`` on states far from equilibrium (the pole below horizontal),
  so V cannot fall to ≈ 0 where the pendulum is not near upright, and a controller that never swings up is seen;
- scale anchor: ``log(V(z_anchor))²``, V = 1 at a reference far state (the hanging rest state); after training
  ``calibrate`` makes this exact by rescaling V.

The update is one pure jitted function; ``fit_lyapunov`` scans it in chunks under a progress bar. Runs are
deterministic for a given key.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from tqdm.auto import tqdm

from compact_jax.envs.pendulum import PendulumSwingup
from compact_jax.envs.rollout import feedback
from compact_jax.envs.scripted import ScriptedController
from compact_jax.lyapunov.closed_loop import encode, make_controller, trace_episode
from compact_jax.lyapunov.metrics import StabilityCriteria
from compact_jax.lyapunov.model import CONSTANTS, LyapunovConfig, LyapunovNet, constants, init_lyapunov
from compact_jax.tdmpc.config import ModelConfig, TDMPCConfig

DATA_CONTROLLERS = ("policy", "plan", "scripted")


@dataclasses.dataclass(frozen=True)
class LyapunovTrainConfig:
    """Settings of ``fit_lyapunov``.

    ``alpha``: required relative decrease per step (the hinge's ``1 − α``; κ ≈ 0.01 in the discrete-time
    literature). ``far_level``: the least V allowed on far states, in the calibrated units (V = 1 hanging at rest).
    ``batch_episodes``: episodes per update. ``scale_floor``: latent scales below this fraction of the mean scale are
    raised to it (dead latent dimensions are not amplified).
    """

    steps: int = 3000
    batch_episodes: int = 32
    lr: float = 1e-3
    grad_clip_norm: float = 1.0
    alpha: float = 0.02
    far_level: float = 0.05
    decrease_weight: float = 1.0
    fit_weight: float = 1.0
    far_weight: float = 1.0
    anchor_weight: float = 0.0
    scale_floor: float = 0.01
    chunk: int = 100

    def __post_init__(self):
        for name in ("steps", "batch_episodes", "chunk"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.alpha < 1:
            raise ValueError(f"alpha must be in (0, 1), got {self.alpha}")
        if not (self.lr > 0 and self.far_level > 0 and self.grad_clip_norm > 0 and self.scale_floor > 0):
            raise ValueError("lr, far_level, grad_clip_norm and scale_floor must be > 0")

    @classmethod
    def default(cls) -> "LyapunovTrainConfig":
        return cls()

    def replace(self, **changes) -> "LyapunovTrainConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@struct.dataclass
class LyapunovData:
    """``N`` episodes: latents ``z`` (N, T+1, d); ``decrease`` (N, T) marks the steps t → t+1 that must decrease V;
    ``target`` (N, T+1) a value for V where one is known (NaN elsewhere; 0 at equilibrium); ``far`` (N, T+1) the
    states far from equilibrium."""

    z: jax.Array
    decrease: jax.Array
    target: jax.Array
    far: jax.Array

    @property
    def num_episodes(self) -> int:
        return self.z.shape[0]

    def validate(self) -> None:
        n, t1, _ = self.z.shape
        expected = {"decrease": (n, t1 - 1), "target": (n, t1), "far": (n, t1)}
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"LyapunovData.{name} must have shape {shape}, got {getattr(self, name).shape}")
        if not bool(jnp.any(self.decrease)):
            raise ValueError("LyapunovData has no step marked for decrease: no episode moves toward equilibrium")
        if not bool(jnp.all(jnp.isfinite(self.z))):
            raise ValueError("LyapunovData.z contains non-finite latents")


@struct.dataclass
class TrainState:
    params: Any
    opt_state: Any
    step: jax.Array


# -- data ---------------------------------------------------------------------------------------------------------
def equilibrium_latents(env: PendulumSwingup, ref_params, model_cfg: ModelConfig) -> tuple[jax.Array, jax.Array]:
    """``(z*, z_down)``: the reference latents of the pendulum at rest upright (the equilibrium) and hanging down
    (the scale anchor), each from three identical frames."""
    z_up = encode(model_cfg, ref_params, env.render_state(0.0))
    z_down = encode(model_cfg, ref_params, env.render_state(math.pi))
    return z_up, z_down


def training_starts(key: jax.Array, num_episodes: int, velocity_range: float) -> tuple[jax.Array, jax.Array]:
    """Initial ``(angles, angular velocities)`` of ``num_episodes`` training episodes: the first half the task's
    random starts (angle uniform in [-π, π), at rest), the rest perturbed states with a velocity uniform in
    ±``velocity_range`` rad/s."""
    if num_episodes < 2:
        raise ValueError(f"need at least 2 training episodes, got {num_episodes}")
    k_angle, k_vel = jax.random.split(key)
    angles = jax.random.uniform(k_angle, (num_episodes,), minval=-jnp.pi, maxval=jnp.pi)
    velocities = jax.random.uniform(k_vel, (num_episodes,), minval=-velocity_range, maxval=velocity_range)
    velocities = velocities.at[: num_episodes // 2].set(0.0)
    return angles, velocities


@partial(jax.jit, static_argnames=("env", "cfg", "controller", "length"))
def collect_latent_episodes(
    ref_params,
    ctrl_params,
    angles: jax.Array,
    velocities: jax.Array,
    key: jax.Array,
    *,
    env: PendulumSwingup,
    cfg: TDMPCConfig,
    controller: str,
    length: int | None = None,
) -> dict[str, jax.Array]:
    """Closed-loop episodes from the given starts: ``{"z": (N, T+1, d), "angle": (N, T+1), "reward": (N, T)}``,
    latents of the reference encoder ``ref_params``.

    ``controller``: ``"policy"`` / ``"plan"`` (the agent ``ctrl_params`` in that mode) or ``"scripted"`` (the
    energy-pumping + LQR swing-up of ``compact_jax.envs.scripted``; ``ctrl_params`` is then unused).
    """
    if controller == "scripted":
        act, carry = feedback(ScriptedController(env.config)), None
    elif controller in ("policy", "plan"):
        act, carry = make_controller(ctrl_params, cfg, controller)
    else:
        raise ValueError(f"unknown data controller {controller!r}; choose one of {DATA_CONTROLLERS}")

    def features(state):
        return {"z": encode(cfg.model, ref_params, state.obs), "angle": state.info["angle"]}

    def one(angle, velocity, k):
        stacked, reward = trace_episode(env, act, carry, env.reset_to(angle, velocity), k, features, length)
        return {**stacked, "reward": reward}

    return jax.vmap(one)(angles, velocities, jax.random.split(key, angles.shape[0]))


def pendulum_labels(z: jax.Array, angle: jax.Array, tolerance_deg: float = 8.0, hold: int = 10) -> LyapunovData:
    """Masks and targets from hinge angles ``(N, T+1)``.

    An episode *converges* when its pole is within ``tolerance_deg`` of upright from some step ``s`` to the end,
    with at least ``hold`` steps there. Its steps ``t < s`` move toward equilibrium (decrease) and its target is the
    time to go, ``max(s − t, 0) / s_ref`` (0 from ``s`` on), with ``s_ref`` the median ``s`` of the converging
    episodes; states with the pole below horizontal are far. Non-converging episodes only contribute far states.
    """
    angle = jnp.asarray(angle)
    n, t1 = angle.shape
    near = jnp.abs(angle) < math.radians(tolerance_deg)
    tail = jnp.flip(jax.lax.cummin(jnp.flip(near.astype(jnp.int32), axis=1), axis=1), axis=1).astype(bool)
    settle = jnp.where(tail[:, -1], jnp.argmax(tail, axis=1), t1)
    converged = settle <= t1 - hold
    s_ref = jnp.maximum(jnp.nanmedian(jnp.where(converged, settle, jnp.nan)), 1.0)
    steps = jnp.arange(t1)
    decrease = converged[:, None] & (steps[None, :-1] < settle[:, None])
    to_go = jnp.maximum(settle[:, None] - steps[None, :], 0) / s_ref
    target = jnp.where(converged[:, None], to_go, jnp.nan)
    far = jnp.cos(angle) < 0.0
    return LyapunovData(z=jnp.asarray(z, jnp.float32), decrease=decrease, target=target, far=far)


def latent_scale(z: jax.Array, floor: float) -> jax.Array:
    """Per-dimension standard deviation of latents ``(..., d)``, raised to at least ``floor`` × its mean."""
    std = jnp.std(jnp.reshape(z, (-1, z.shape[-1])), axis=0)
    return jnp.maximum(std, floor * jnp.mean(std) + 1e-12)


# -- loss and update ----------------------------------------------------------------------------------------------
def _masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    return jnp.sum(jnp.where(mask, x, 0.0)) / jnp.maximum(jnp.sum(mask), 1)


def lyapunov_loss(
    params,
    consts: dict,
    batch: LyapunovData,
    z_anchor: jax.Array,
    lyap_cfg: LyapunovConfig,
    tcfg: LyapunovTrainConfig,
    criteria: StabilityCriteria,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The training loss of the module docstring and its terms."""
    net = LyapunovNet(lyap_cfg)
    variables = {"params": params, CONSTANTS: consts}
    v = net.apply(variables, batch.z)  # (B, T+1)
    v_ref = jax.lax.stop_gradient(jnp.maximum(v[:, :1], criteria.v0_floor))
    hinge = jnp.maximum(v[:, 1:] - (1.0 - tcfg.alpha) * v[:, :-1], 0.0) / v_ref
    terms = {
        "decrease": _masked_mean(hinge, batch.decrease),
        "fit": _masked_mean((v - jnp.nan_to_num(batch.target)) ** 2, jnp.isfinite(batch.target)),
        "far": _masked_mean(jnp.maximum(tcfg.far_level - v, 0.0) / tcfg.far_level, batch.far),
        "anchor": jnp.log(net.apply(variables, z_anchor) + 1e-12) ** 2,
    }
    total = (
        tcfg.decrease_weight * terms["decrease"]
        + tcfg.fit_weight * terms["fit"]
        + tcfg.far_weight * terms["far"]
        + tcfg.anchor_weight * terms["anchor"]
    )
    terms["violation_fraction"] = _masked_mean(hinge > 0, batch.decrease)
    return total, {"loss": total, **terms}


def make_optimizer(tcfg: LyapunovTrainConfig) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(tcfg.grad_clip_norm), optax.adam(tcfg.lr))


@partial(jax.jit, static_argnames=("num_updates", "lyap_cfg", "tcfg", "criteria"))
def train_chunk(
    state: TrainState,
    consts: dict,
    data: LyapunovData,
    z_anchor: jax.Array,
    key: jax.Array,
    *,
    num_updates: int,
    lyap_cfg: LyapunovConfig,
    tcfg: LyapunovTrainConfig,
    criteria: StabilityCriteria,
) -> tuple[TrainState, dict[str, jax.Array]]:
    """``num_updates`` updates, each on ``batch_episodes`` episodes drawn without replacement; returns the new state
    and the chunk's mean loss terms."""
    opt = make_optimizer(tcfg)
    n = data.num_episodes
    size = min(tcfg.batch_episodes, n)

    def update(st, k):
        idx = jax.random.choice(k, n, (size,), replace=False)
        batch = jax.tree.map(lambda x: x[idx], data)
        grads, logs = jax.grad(lyapunov_loss, has_aux=True)(st.params, consts, batch, z_anchor, lyap_cfg, tcfg,
                                                            criteria)
        updates, opt_state = opt.update(grads, st.opt_state, st.params)
        return TrainState(optax.apply_updates(st.params, updates), opt_state, st.step + 1), logs

    state, logs = jax.lax.scan(update, state, jax.random.split(key, num_updates))
    return state, jax.tree.map(jnp.mean, logs)


def calibrate(lyap_cfg: LyapunovConfig, variables: dict, z_anchor: jax.Array) -> dict:
    """``variables`` with the output scale set so that ``V(z_anchor) = 1`` (V stays positive definite)."""
    v_anchor = LyapunovNet(lyap_cfg).apply(variables, z_anchor)
    if not bool(jnp.isfinite(v_anchor) & (v_anchor > 0)):
        raise ValueError(f"cannot calibrate V: V(z_anchor) = {float(v_anchor)}")
    c = variables[CONSTANTS]
    return {**variables, CONSTANTS: constants(c["z_star"], c["scale"], c["out_scale"] / v_anchor)}


def fit_lyapunov(
    data: LyapunovData,
    z_star: jax.Array,
    z_anchor: jax.Array,
    key: jax.Array,
    lyap_cfg: LyapunovConfig,
    tcfg: LyapunovTrainConfig = LyapunovTrainConfig(),
    criteria: StabilityCriteria = StabilityCriteria(),
    progress: bool = True,
) -> tuple[dict, list[dict[str, float]]]:
    """Train V on ``data`` (equilibrium ``z_star``, scale anchor ``z_anchor``); returns the calibrated variables
    and the log (one row of mean loss terms per chunk of ``tcfg.chunk`` updates)."""
    data.validate()
    if z_star.shape != (lyap_cfg.latent_dim,) or z_anchor.shape != (lyap_cfg.latent_dim,):
        raise ValueError(
            f"z_star and z_anchor must have shape ({lyap_cfg.latent_dim},), got {z_star.shape}, {z_anchor.shape}"
        )
    k_init, k_train = jax.random.split(key)
    variables = init_lyapunov(lyap_cfg, k_init, z_star, latent_scale(data.z, tcfg.scale_floor))
    consts = variables[CONSTANTS]
    state = TrainState(variables["params"], make_optimizer(tcfg).init(variables["params"]), jnp.zeros((), jnp.int32))
    sizes = [tcfg.chunk] * (tcfg.steps // tcfg.chunk) + ([tcfg.steps % tcfg.chunk] if tcfg.steps % tcfg.chunk else [])
    log = []
    with tqdm(total=tcfg.steps, desc="train V", unit="update", disable=not progress) as bar:
        for i, size in enumerate(sizes):
            state, logs = train_chunk(state, consts, data, z_anchor, jax.random.fold_in(k_train, i),
                                      num_updates=size, lyap_cfg=lyap_cfg, tcfg=tcfg, criteria=criteria)
            row = {"step": int(state.step), **{k: float(v) for k, v in logs.items()}}
            if not np.isfinite(row["loss"]):
                raise FloatingPointError(f"V training diverged at update {row['step']}: loss {row['loss']}")
            log.append(row)
            bar.update(size)
            bar.set_postfix(loss=f"{row['loss']:.4f}", viol=f"{row['violation_fraction']:.3f}")
    variables = {"params": state.params, CONSTANTS: consts}
    return calibrate(lyap_cfg, variables, z_anchor), log
