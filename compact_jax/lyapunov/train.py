"""Training the neural Lyapunov function as the cost-to-go of the dense closed loop (COM-PACT, Sec. "Performance
Evaluation Function"; the discrete-time decrease condition with a margin of Wu et al. 2023 / Yang et al. 2024;
counterexample-guided retraining as in Chang et al. 2019).

The data are ``N`` episodes of the dense closed loop, latents ``z_0 … z_T`` with the stage cost ``c_t ≥ 0`` of each
step and the cost to go ``J_t = Σ_{k≥t} c_k`` measured on the true state (``LyapunovData``;
``compact_jax.lyapunov.data`` builds them for the pendulum). ``J`` falls by exactly ``c_t`` every step, also through
a miss-and-retry, so it is a Lyapunov function of the dense loop on the data; V learns it. V is positive definite
with ``V(z*) = 0`` by construction (``model.LyapunovNet``), so the loss (``lyapunov_loss``) only shapes it:

- fit: ``(V_t − J_t)² / (1 + J_t)`` where ``J`` is known (relative to the size of the target, so the small values
  near the equilibrium, where the verdict's band lies, are fitted as closely as the large ones far from it);
- Bellman: ``(ΔV_t + c_t)²`` (``ΔV − ΔJ``) on the dense loop's steps, so V's *differences* follow J's, not only its
  values;
- decrease, trained in with a margin: ``w_t · max(0, ΔV_t + m · c_t)`` — V must fall by at least the fraction ``m``
  of the stage cost on every step of the dense loop; ``w_t`` (default 1) is raised on counterexamples, the steps of
  fresh episodes where the decrease failed (``counterexample_weights``), before retraining;
- lower bound: ``max(0, lower − V)²`` where V must be at least some value (e.g. the partial cost to go of an episode
  cut before it settles).

No noise is added to the latents (noise proportional to a latent's distance from z* erases where the state is and
leaves only its radius). V is in the units of ``J``: agent steps of stage cost to go. The update is pure and jitted;
``fit_lyapunov`` scans it in chunks under a progress bar, deterministic for a given key, and can start from earlier
variables (retraining).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from tqdm.auto import tqdm

from compact_jax.lyapunov.model import CONSTANTS, LyapunovConfig, LyapunovNet, init_lyapunov, lyapunov_value


@dataclasses.dataclass(frozen=True)
class LyapunovTrainConfig:
    """Settings of ``fit_lyapunov`` (see the module docstring for the loss terms).

    ``margin``: the decrease required per step as a fraction ``m`` of the stage cost. ``batch_episodes``: episodes
    per update. Adam with a cosine decay from ``lr`` to ``lr · lr_final_frac``, gradients clipped to
    ``grad_clip_norm``. ``scale_floor``: latent scales below this fraction of the mean scale are raised to it, so
    dead latent dimensions are not amplified. ``chunk``: updates per jitted scan (one progress-bar tick).
    """

    steps: int = 6000
    batch_episodes: int = 64
    lr: float = 2e-3
    lr_final_frac: float = 0.02
    grad_clip_norm: float = 1.0
    margin: float = 0.5
    fit_weight: float = 1.0
    bellman_weight: float = 1.0
    decrease_weight: float = 10.0
    lower_weight: float = 1.0
    scale_floor: float = 0.01
    chunk: int = 100

    def __post_init__(self):
        for name in ("steps", "batch_episodes", "chunk"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.margin <= 1:
            raise ValueError(f"margin must be in [0, 1] (a fraction of the stage cost), got {self.margin}")
        for name in ("lr", "lr_final_frac", "grad_clip_norm", "scale_floor"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("fit_weight", "bellman_weight", "decrease_weight", "lower_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")

    @classmethod
    def default(cls) -> "LyapunovTrainConfig":
        return cls()

    @classmethod
    def retrain(cls) -> "LyapunovTrainConfig":
        """A counterexample round: fewer updates from the trained V at a lower learning rate."""
        return cls(steps=2000, lr=5e-4)

    @classmethod
    def tiny(cls) -> "LyapunovTrainConfig":
        """For tests."""
        return cls(steps=40, batch_episodes=8, chunk=20)

    def replace(self, **changes) -> "LyapunovTrainConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@struct.dataclass
class LyapunovData:
    """``N`` episodes of the dense closed loop.

    ``z`` (N, T+1, d) latents; ``cost`` (N, T) the stage cost of each step t → t+1 (what J loses on it);
    ``decrease`` (N, T) the steps on which the decrease and Bellman terms apply; ``target`` (N, T+1) the cost to go
    where it is known (NaN elsewhere); ``lower`` (N, T+1) a lower bound on V (0 where there is none); ``weight``
    (N, T) the decrease term's weight per step (1, raised on counterexamples).
    """

    z: jax.Array
    cost: jax.Array
    decrease: jax.Array
    target: jax.Array
    lower: jax.Array
    weight: jax.Array

    @property
    def num_episodes(self) -> int:
        return self.z.shape[0]

    def validate(self) -> None:
        """Raise ``ValueError`` for inconsistent shapes, non-finite latents or nothing to decrease."""
        if self.z.ndim != 3 or self.z.shape[1] < 2:
            raise ValueError(f"LyapunovData.z must have shape (N, T+1, d) with T >= 1, got {self.z.shape}")
        n, t1, _ = self.z.shape
        expected = {"cost": (n, t1 - 1), "decrease": (n, t1 - 1), "target": (n, t1), "lower": (n, t1),
                    "weight": (n, t1 - 1)}
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"LyapunovData.{name} must have shape {shape}, got {getattr(self, name).shape}")
        if not bool(jnp.any(self.decrease)):
            raise ValueError("LyapunovData has no step marked for decrease: no episode moves toward equilibrium")
        if not bool(jnp.all(jnp.isfinite(self.z))):
            raise ValueError("LyapunovData.z contains non-finite latents")
        if not bool(jnp.all(jnp.where(self.decrease, jnp.isfinite(self.cost) & (self.cost >= 0), True))):
            raise ValueError("LyapunovData.cost must be finite and >= 0 on the decrease steps")

    @staticmethod
    def concatenate(parts: list["LyapunovData"]) -> "LyapunovData":
        """The episodes of ``parts`` (same T and d) as one data set."""
        return jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *parts)


@struct.dataclass
class LyapunovTrainState:
    params: Any
    opt_state: Any
    step: jax.Array


def cost_to_go(cost: jax.Array) -> jax.Array:
    """``out[..., t] = Σ_{k ≥ t} cost[..., k]`` over the last (time) axis."""
    return jnp.flip(jnp.cumsum(jnp.flip(cost, axis=-1), axis=-1), axis=-1)


def latent_scale(z: jax.Array, floor: float) -> jax.Array:
    """Per-dimension standard deviation of latents ``(..., d)``, raised to at least ``floor`` × its mean."""
    std = jnp.std(jnp.reshape(z, (-1, z.shape[-1])), axis=0)
    return jnp.maximum(std, floor * jnp.mean(std) + 1e-12)


def _masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    return jnp.sum(jnp.where(mask, x, 0.0)) / jnp.maximum(jnp.sum(mask), 1)


def decrease_excess(v: jax.Array, cost: jax.Array, margin: float) -> jax.Array:
    """``ΔV_t + m · c_t`` per step (> 0: the decrease with margin fails) for traces ``v`` (..., T+1)."""
    return v[..., 1:] - v[..., :-1] + margin * cost


def lyapunov_loss(params, consts: dict, batch: LyapunovData, lyap_cfg: LyapunovConfig, tcfg: LyapunovTrainConfig
                  ) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The training loss of the module docstring and its terms (plus the fraction of decrease steps failed)."""
    v = LyapunovNet(lyap_cfg).apply({"params": params, CONSTANTS: consts}, batch.z)  # (B, T+1)
    dv = v[:, 1:] - v[:, :-1]
    cost = jnp.where(batch.decrease, batch.cost, 0.0)
    has_target = jnp.isfinite(batch.target)
    target = jnp.where(has_target, batch.target, 0.0)
    excess = decrease_excess(v, cost, tcfg.margin)
    bellman_mask = batch.decrease & has_target[:, 1:] & has_target[:, :-1]
    terms = {
        "fit": _masked_mean((v - target) ** 2 / (1.0 + target), has_target),
        "bellman": _masked_mean((dv + cost) ** 2, bellman_mask),
        "decrease": _masked_mean(batch.weight * jnp.maximum(excess, 0.0), batch.decrease),
        "lower": jnp.mean(jnp.maximum(batch.lower - v, 0.0) ** 2),
    }
    total = (tcfg.fit_weight * terms["fit"] + tcfg.bellman_weight * terms["bellman"]
             + tcfg.decrease_weight * terms["decrease"] + tcfg.lower_weight * terms["lower"])
    failed = batch.decrease & (cost > 0) & (excess > 0)
    return total, {"loss": total, **terms, "decrease_failed": _masked_mean(failed, batch.decrease & (cost > 0))}


def make_optimizer(tcfg: LyapunovTrainConfig) -> optax.GradientTransformation:
    schedule = optax.cosine_decay_schedule(tcfg.lr, tcfg.steps, alpha=tcfg.lr_final_frac)
    return optax.chain(optax.clip_by_global_norm(tcfg.grad_clip_norm), optax.adam(schedule))


@partial(jax.jit, static_argnames=("num_updates", "lyap_cfg", "tcfg"))
def train_chunk(state: LyapunovTrainState, consts: dict, data: LyapunovData, key: jax.Array, *, num_updates: int,
                lyap_cfg: LyapunovConfig, tcfg: LyapunovTrainConfig) -> tuple[LyapunovTrainState, dict[str, jax.Array]]:
    """``num_updates`` updates, each on ``batch_episodes`` episodes drawn without replacement; returns the new state
    and the chunk's mean loss terms."""
    opt = make_optimizer(tcfg)
    n = data.num_episodes
    size = min(tcfg.batch_episodes, n)

    def update(st, k):
        idx = jax.random.choice(k, n, (size,), replace=False)
        batch = jax.tree.map(lambda x: x[idx], data)
        grads, logs = jax.grad(lyapunov_loss, has_aux=True)(st.params, consts, batch, lyap_cfg, tcfg)
        updates, opt_state = opt.update(grads, st.opt_state, st.params)
        return LyapunovTrainState(optax.apply_updates(st.params, updates), opt_state, st.step + 1), logs

    state, logs = jax.lax.scan(update, state, jax.random.split(key, num_updates))
    return state, jax.tree.map(jnp.mean, logs)


def counterexample_weights(v: jax.Array, data: LyapunovData, margin: float, boost: float) -> jax.Array:
    """``data.weight`` raised by ``boost`` on the counterexamples of V's traces ``v`` (N, T+1) on ``data``: the
    decrease steps with a stage cost where V does not fall by the margin (``decrease_excess > 0``)."""
    failed = data.decrease & (data.cost > 0) & (decrease_excess(v, data.cost, margin) > 0)
    return jnp.where(failed, data.weight + boost, data.weight)


def fit_lyapunov(
    data: LyapunovData,
    z_star: jax.Array,
    key: jax.Array,
    lyap_cfg: LyapunovConfig,
    tcfg: LyapunovTrainConfig = LyapunovTrainConfig(),
    progress: bool = True,
    init: dict | None = None,
) -> tuple[dict, list[dict[str, float]]]:
    """Train V on ``data`` with equilibrium ``z_star``; ``init``: variables to continue from (a counterexample
    round), else fresh ones with the latent scale of ``data``.

    Returns the variables (``V(z_star) = 0``) and the log: one row of mean loss terms per chunk of ``tcfg.chunk``
    updates.
    """
    data.validate()
    z_star = jnp.asarray(z_star, jnp.float32)
    if data.z.shape[-1] != lyap_cfg.latent_dim:
        raise ValueError(f"latents have size {data.z.shape[-1]}, the Lyapunov net expects {lyap_cfg.latent_dim}")
    if z_star.shape != (lyap_cfg.latent_dim,):
        raise ValueError(f"z_star must have shape ({lyap_cfg.latent_dim},), got {z_star.shape}")
    k_init, k_train = jax.random.split(key)
    variables = init if init is not None else init_lyapunov(lyap_cfg, k_init, z_star,
                                                            latent_scale(data.z, tcfg.scale_floor))
    consts = variables[CONSTANTS]
    params = variables["params"]
    state = LyapunovTrainState(params, make_optimizer(tcfg).init(params), jnp.zeros((), jnp.int32))
    sizes = [tcfg.chunk] * (tcfg.steps // tcfg.chunk) + ([tcfg.steps % tcfg.chunk] if tcfg.steps % tcfg.chunk else [])
    log = []
    with tqdm(total=tcfg.steps, desc="train V", unit="update", disable=not progress) as bar:
        for i, size in enumerate(sizes):
            state, logs = train_chunk(state, consts, data, jax.random.fold_in(k_train, i), num_updates=size,
                                      lyap_cfg=lyap_cfg, tcfg=tcfg)
            row = {"step": int(state.step), **{k: float(v) for k, v in logs.items()}}
            if not np.isfinite(row["loss"]):
                raise FloatingPointError(f"V training diverged at update {row['step']}: loss {row['loss']}")
            log.append(row)
            bar.update(size)
            bar.set_postfix(loss=f"{row['loss']:.4f}", failed=f"{row['decrease_failed']:.3f}")
    return {"params": state.params, CONSTANTS: consts}, log


def counterexample_rounds(data: LyapunovData, variables: dict, z_star: jax.Array, key: jax.Array,
                          lyap_cfg: LyapunovConfig, tcfg: LyapunovTrainConfig, rcfg: LyapunovTrainConfig,
                          fresh: Callable[[int], LyapunovData], rounds: int, boost: float,
                          on_round: Callable[[int], None] | None = None
                          ) -> tuple[LyapunovData, dict, list[dict[str, float]], list[dict[str, Any]]]:
    """Counterexample-guided refits (CEGIS): each round adds ``fresh(r)`` — newly collected, labelled episodes of
    the same loop — to ``data``, up-weights every step where V fails to decrease by the margin
    (``counterexample_weights``, ``boost``) and continues the fit from ``variables`` with ``rcfg`` (the PRNG key
    of round ``r`` is ``fold_in(key, r + 1)``). ``on_round(r)`` is called before each collection (progress).
    Returns the grown data, the variables, the log of the refits and one summary row per round."""
    log, summary = [], []
    for r in range(rounds):
        if on_round is not None:
            on_round(r)
        new = fresh(r)
        data = LyapunovData.concatenate([data, new])
        v = lyapunov_value(lyap_cfg, variables, data.z)
        failed = np.asarray(data.decrease & (data.cost > 0) & (decrease_excess(v, data.cost, tcfg.margin) > 0))
        n_fresh = int(np.shape(new.z)[0])
        data = data.replace(weight=counterexample_weights(v, data, tcfg.margin, boost))
        variables, more = fit_lyapunov(data, z_star, jax.random.fold_in(key, r + 1), lyap_cfg, rcfg, progress=False,
                                       init=variables)
        log += more
        summary.append({"round": r + 1, "fresh_episodes": n_fresh,
                        "fresh_counterexample_steps": int(failed[-n_fresh:].sum()),
                        "fresh_decrease_steps": int(np.asarray(new.decrease & (new.cost > 0)).sum()),
                        "counterexample_steps_all_data": int(failed.sum()), "final_loss": more[-1]})
    return data, variables, log, summary
