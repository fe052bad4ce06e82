"""Fine-tuning after pruning (COM-PACT, Sec. "Pruning Coefficient Search": post-pruning fine-tuning): distil the
dense agent into the compacted one, on the states the *pruned* controller visits (DAgger, Ross et al. 2011).

The student is the compacted TOLD (``pruning.compact`` of the compensated params, at its own widths), so there are
no masks to hold fixed: the removed units are gone, and every gradient step is as cheap as the pruned model. Each
*collection* (every ``collect_every`` steps) runs ``episodes_per_collect`` closed-loop episodes of the student's
policy from fresh random starts and adds their observations to a ring buffer; the very first collection runs the
dense teacher instead (DAgger's first round is the expert's). Targets come from the dense teacher on the same
observations (no gradient through it):

- ``"policy"`` (the controller ``tanh(π(h(obs)))``): ``‖a_s − a_t‖²`` on the actions, plus ``latent_weight ·
  ‖h_s − h_t‖² / Var(h_t)`` on the latents (which keeps the encoder's features, and gives the convolutions a
  gradient where the action saturates);
- ``"plan"`` (MPPI reads every head): the latent as above, the next latent ``d(z, a)``, the reward, both Q values and
  the policy action, each normalised by the teacher's variance, with ``a`` half the teacher's action and half
  uniform in [−1, 1] (the planner samples widely) and every student head fed the student's own latent. The
  states still come from the student's *policy*: MPPI rollouts cost ≈ 400× more.

Adam with global-norm clipping (optax). The step ``i``'s randomness is ``fold_in(key, i)`` and a checkpoint holds
the params, the optimiser state and the buffer, so ``resume`` continues exactly.
"""

from __future__ import annotations

import dataclasses
import time
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from tqdm.auto import tqdm

from compact_jax.streams import episode_keys, stream_key
from compact_jax.envs.pendulum import PendulumSwingup
from compact_jax.pruning import expand
from compact_jax.search.calibration import dense_observations
from compact_jax.search.compacted import compacted_agent
from compact_jax.tdmpc.checkpoint import load_training, read_training_metadata, save_training
from compact_jax.tdmpc.config import TDMPCConfig
from compact_jax.tdmpc.model import TOLD
from compact_jax.tdmpc.controller import CONTROLLERS, controller_kind



@dataclasses.dataclass(frozen=True)
class FinetuneConfig:
    """Distillation settings; ``steps`` gradient steps of ``batch_size`` observations."""

    steps: int = 1000
    batch_size: int = 256
    learning_rate: float = 3e-4
    grad_clip: float = 1.0
    collect_every: int = 100
    episodes_per_collect: int = 8
    buffer_episodes: int = 64
    latent_weight: float = 0.1
    checkpoint_every: int = 200

    def __post_init__(self):
        for name in ("steps", "batch_size", "collect_every", "episodes_per_collect", "buffer_episodes",
                     "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"fine-tuning {name} must be >= 1, got {getattr(self, name)}")
        if self.buffer_episodes < self.episodes_per_collect:
            raise ValueError(f"buffer_episodes ({self.buffer_episodes}) must hold at least one collection "
                             f"({self.episodes_per_collect} episodes)")
        for name in ("learning_rate", "grad_clip"):
            if not getattr(self, name) > 0:
                raise ValueError(f"fine-tuning {name} must be > 0, got {getattr(self, name)}")
        if not self.latent_weight >= 0:
            raise ValueError(f"latent_weight must be >= 0, got {self.latent_weight}")

    @classmethod
    def default(cls, steps: int = 1000) -> FinetuneConfig:
        return cls(steps=steps)

    @classmethod
    def tiny(cls, steps: int = 4) -> FinetuneConfig:
        """For tests."""
        return cls(steps=steps, batch_size=16, collect_every=2, episodes_per_collect=2, buffer_episodes=4,
                   checkpoint_every=2)


@struct.dataclass
class FinetuneState:
    """What changes during fine-tuning: the student's params, Adam's state, the observation ring buffer
    ``obs`` (capacity, H, W, C) with ``size`` filled rows and write position ``position``, and the step."""

    params: Any
    opt_state: Any
    obs: jax.Array
    size: jax.Array
    position: jax.Array
    step: jax.Array


def optimizer(config: FinetuneConfig) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(config.grad_clip), optax.adam(config.learning_rate))


def init_state(student_params, env: PendulumSwingup, config: FinetuneConfig) -> FinetuneState:
    capacity = config.buffer_episodes * (env.episode_length + 1)
    return FinetuneState(params=student_params, opt_state=optimizer(config).init(student_params),
                         obs=jnp.zeros((capacity, *env.observation_size), jnp.uint8), size=jnp.zeros((), jnp.int32),
                         position=jnp.zeros((), jnp.int32), step=jnp.zeros((), jnp.int32))


def _told_outputs(cfg: TDMPCConfig, params, obs, actions, controller: str) -> dict[str, jax.Array]:
    model = TOLD(cfg.model)
    z = model.apply(params, obs, method="encode")
    out = {"latent": z, "pi": model.apply(params, z, method="pi")}
    if controller_kind(controller).plans:
        z_next, r = model.apply(params, z, actions, method="next")
        q1, q2 = model.apply(params, z, actions, method="Q")
        out.update(next=z_next, reward=r, q1=q1, q2=q2)
    return out


def distillation_loss(student_params, teacher_params, obs, actions, *, student_cfg: TDMPCConfig,
                      teacher_cfg: TDMPCConfig, controller: str, latent_weight: float) -> tuple[jax.Array, dict]:
    """The distillation loss of one batch (see the module docstring) and its terms."""
    teacher = jax.lax.stop_gradient(_told_outputs(teacher_cfg, teacher_params, obs, actions, controller))
    student = _told_outputs(student_cfg, student_params, obs, actions, controller)

    def normalised(name):
        t = teacher[name]
        return jnp.mean((student[name] - t) ** 2) / (jnp.mean(jnp.var(t, axis=0)) + 1e-6)

    terms = {"action": jnp.mean((student["pi"] - teacher["pi"]) ** 2)}
    if student["latent"].shape == teacher["latent"].shape:
        terms["latent"] = normalised("latent")
    if controller_kind(controller).plans:
        terms.update({name: normalised(name) for name in ("next", "reward", "q1", "q2")
                      if student[name].shape == teacher[name].shape})
    weights = {"action": 1.0, "latent": latent_weight}
    loss = sum(weights.get(k, 1.0) * v for k, v in terms.items())
    return loss, terms


@partial(jax.jit, static_argnames=("student_cfg", "teacher_cfg", "controller", "config"))
def train_step(state: FinetuneState, teacher_params, key: jax.Array, *, student_cfg: TDMPCConfig,
               teacher_cfg: TDMPCConfig, controller: str, config: FinetuneConfig) -> tuple[FinetuneState, dict]:
    """One gradient step on a minibatch of the buffer, drawn with ``fold_in(key, step)``; the new state and the
    loss terms. (One jitted call per step: XLA:CPU runs the same step inside a ``lax.scan`` ≈ 10× slower.)"""
    loss_fn = partial(distillation_loss, student_cfg=student_cfg, teacher_cfg=teacher_cfg, controller=controller,
                      latent_weight=config.latent_weight)
    k_idx, k_act, k_mix = jax.random.split(jax.random.fold_in(key, state.step), 3)
    idx = jax.random.randint(k_idx, (config.batch_size,), 0, jnp.maximum(state.size, 1))
    obs = state.obs[idx]
    actions = None
    if controller_kind(controller).plans:
        model = TOLD(teacher_cfg.model)
        teacher_a = model.apply(teacher_params, model.apply(teacher_params, obs, method="encode"), method="pi")
        uniform = jax.random.uniform(k_act, teacher_a.shape, minval=-1.0, maxval=1.0)
        actions = jnp.where(jax.random.bernoulli(k_mix, 0.5, (config.batch_size, 1)), teacher_a, uniform)
    (loss, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, teacher_params, obs, actions)
    updates, opt_state = optimizer(config).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    return state.replace(params=params, opt_state=opt_state, step=state.step + 1), {"loss": loss, **terms}


def add_observations(state: FinetuneState, obs: jax.Array) -> FinetuneState:
    """Write ``obs`` into the ring buffer (the oldest rows are overwritten)."""
    capacity = state.obs.shape[0]
    rows = (state.position + jnp.arange(obs.shape[0])) % capacity
    return state.replace(obs=state.obs.at[rows].set(obs), size=jnp.minimum(state.size + obs.shape[0], capacity),
                         position=(state.position + obs.shape[0]) % capacity)


def collection_keys(seed: int, collection: int, episodes: int) -> jax.Array:
    """Start keys of collection ``collection`` (its own stream, ``streams.episode_keys``)."""
    return episode_keys(seed, "finetune_collection", episodes, collection)


def finetune(student_cfg: TDMPCConfig, student_params, teacher_cfg: TDMPCConfig, teacher_params,
             env: PendulumSwingup, config: FinetuneConfig, *, controller: str = "policy", seed: int = 0,
             checkpoint: FinetuneCheckpoint | None = None, resume: bool = False, progress: bool = True
             ) -> tuple[Any, dict]:
    """Distil the teacher into the student for ``config.steps`` steps; ``(student params, log)``.

    ``checkpoint``: written every ``checkpoint_every`` steps and at the end; with ``resume``, the run continues
    from it (when there is one).
    """
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; choose one of {list(CONTROLLERS)}")
    state = init_state(student_params, env, config)
    log: dict[str, Any] = {"rows": [], "wall_s": 0.0}
    if checkpoint is not None and resume:
        restored = checkpoint.load(state)
        if restored is not None:
            state, log = restored
    key = stream_key(seed, "finetune_steps")
    statics = dict(student_cfg=student_cfg, teacher_cfg=teacher_cfg, controller=controller, config=config)
    done = int(state.step)
    with tqdm(total=config.steps, initial=done, desc="fine-tune", unit="step", disable=not progress) as bar:
        while done < config.steps:
            t0 = time.perf_counter()
            collection = done // config.collect_every
            keys = collection_keys(seed, collection, config.episodes_per_collect)
            if collection == 0:  # DAgger's first round: the expert's states
                obs, _ = dense_observations(teacher_params, keys, env=env, cfg=teacher_cfg)
            else:
                obs, _ = dense_observations(state.params, keys, env=env, cfg=student_cfg)
            state = add_observations(state, obs)
            sums: dict[str, float] = {}
            for _ in range(min(config.collect_every, config.steps - done)):
                state, terms = train_step(state, teacher_params, key, **statics)
                sums = {k: sums.get(k, 0.0) + v for k, v in terms.items()}
            terms = {k: v / max(int(state.step) - done, 1) for k, v in sums.items()}
            done = int(state.step)
            log["rows"].append({"step": done, **{k: float(v) for k, v in terms.items()},
                                "wall_s": round(time.perf_counter() - t0, 3)})
            log["wall_s"] = round(log["wall_s"] + log["rows"][-1]["wall_s"], 3)
            if checkpoint is not None and (done % config.checkpoint_every < config.collect_every
                                           or done >= config.steps):
                checkpoint.save(state, log)
            bar.set_postfix(loss=f"{float(terms['loss']):.4f}")
            bar.update(min(done, config.steps) - bar.n)
    return state.params, log


class FinetuneCheckpoint:
    """The resumable state of a fine-tuning run in ``directory`` (a TD-MPC training checkpoint of the student:
    params, optimiser state, buffer; the log and the settings in its metadata). ``settings``: JSON that a resumed
    run must match (the fine-tuning config without ``steps``, the seed, the models)."""

    def __init__(self, directory: str | Path, student_cfg: TDMPCConfig, integrator: str, settings: dict):
        self.directory, self.cfg, self.integrator, self.settings = Path(directory), student_cfg, integrator, settings

    def exists(self) -> bool:
        return (self.directory / "metadata.json").is_file()

    def save(self, state: FinetuneState, log: dict) -> None:
        save_training(self.directory, self.cfg, state, {"settings": self.settings, "log": log},
                      integrator=self.integrator)

    def load(self, template: FinetuneState):
        if not self.exists():
            return None
        _, progress, _ = read_training_metadata(self.directory)
        if progress.get("settings") != self.settings:
            raise ValueError(f"the fine-tuning checkpoint in {str(self.directory)!r} was written with other settings; "
                             "use the same flags or another --out")
        return load_training(self.directory, template), progress["log"]


@dataclasses.dataclass(frozen=True)
class Finetuned:
    """A pruned controller after fine-tuning: the compacted agent ``(cfg, params)``, the same params at the dense
    shapes (``expanded``, zeros where units went) and the distillation ``log``."""

    cfg: TDMPCConfig
    params: Any
    expanded: Any
    log: dict


def finetune_pruned(problem, c, config: FinetuneConfig, seed: int, directory: str | Path | None,
                    resume: bool = False, progress: bool = True, settings: dict | None = None) -> Finetuned:
    """Compact the controller ``problem`` prunes with ``c`` (compensated) and distil the dense agent into it; with
    ``directory``, checkpointed there (and with ``resume`` continued from there). ``problem``: a
    ``search.problem.Problem``."""
    small_cfg, small = compacted_agent(problem.cfg, problem.compensated(c), problem.groups, c)
    ckpt = None
    if directory is not None:
        ckpt = FinetuneCheckpoint(directory, small_cfg, problem.setup.env.config.integrator,
                                  {"finetune": {k: v for k, v in dataclasses.asdict(config).items() if k != "steps"},
                                   "seed": seed, "coefficients": [float(x) for x in np.asarray(c)],
                                   **(settings or {})})
    tuned, log = finetune(small_cfg, small, problem.cfg, problem.params, problem.setup.env, config,
                          controller=problem.setup.controller, seed=seed, checkpoint=ckpt, resume=resume,
                          progress=progress)
    return Finetuned(small_cfg, tuned, expand(problem.groups, tuned, c), log)
