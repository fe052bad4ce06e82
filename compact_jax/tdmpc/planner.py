"""MPPI planning with TOLD (Hansen, Wang & Su, 2022, Sec. 3.1, Alg. 1 and App. B).

``plan`` is one pure jitted function of ``(params, obs, state, key)``: it encodes one observation, rolls
``num_samples`` Gaussian and ``num_pi_trajs`` policy action sequences through the latent dynamics, scores them by

    V = Σ_{t<H} γ^t R(z_t, a_t) + γ^H min(Q1, Q2)(z_H, π(z_H))                      (Hansen et al. 2022, Eq. 6)

and refits the sampling distribution to the ``num_elites`` best with weights exp(τ·(V − V_max)) for
``iterations`` rounds (mean with momentum, std clamped to [min_std, max_std]). The policy sequences' latent
rollout is the same in every round, so it is made once per plan. The executed action is the first
action of one elite drawn by weight — inside the graph (``jax.random.categorical``), so nothing syncs with the host;
the elites are kept in sample order (``elite_indices``), so a rounding difference between runtimes does not change
which one a key draws.
The planning mean is warm-started from the previous step's, shifted by one (``PlannerState``).
``cfg.planner.matmul = "bfloat16"`` runs the rolled-out MLPs in bfloat16 (products from bfloat16 operands, hidden
activations stored in bfloat16, outputs in float32; ``model._layers``, ``hidden_layer``).

``plan`` has no batch dimension of its own; ``jax.vmap`` it over environments (obs, state, key) and/or over a
leading axis of ``params`` (a population of controllers). The configuration is a static argument, so a vmapped
``plan`` compiles once per configuration and input shape.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from flax import struct

from compact_jax.tdmpc.config import TDMPCConfig
from compact_jax.tdmpc.model import TOLD, forward_flops


@struct.dataclass
class PlannerState:
    """What MPPI carries from one step to the next.

    ``mean``: the previous step's final planning mean, shape ``(horizon, action_dim)``.
    ``first``: True at the first step of an episode, where the mean starts at zero instead (TD-MPC's ``t0``).
    """

    mean: jax.Array
    first: jax.Array


def init_planner_state(cfg: TDMPCConfig, batch_shape: tuple[int, ...] = ()) -> PlannerState:
    """The planner state at the start of an episode (for ``batch_shape`` independent environments)."""
    return PlannerState(
        mean=jnp.zeros((*batch_shape, cfg.planner.horizon, cfg.model.action_dim), jnp.float32),
        first=jnp.ones(batch_shape, bool),
    )


def latent_rollout(params, zs: jax.Array, actions: jax.Array, cfg: TDMPCConfig
                   ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The first part of Eq. 6: ``actions`` (horizon, sequences, action_dim) rolled through the latent dynamics from
    ``zs`` (sequences, latent): ``(z_H, Σ_{t<H} γ^t R(z_t, a_t), γ^H)``."""
    pc = cfg.planner
    model = TOLD(cfg.model, matmul=pc.matmul)

    def body(carry, a):
        zt, ret, disc = carry
        zt, r = model.apply(params, zt, a, method=TOLD.next)
        return (zt, ret + disc * r, disc * pc.discount), None

    init = (zs, jnp.zeros(zs.shape[0]), jnp.ones(()))
    return jax.lax.scan(body, init, actions)[0]


def terminal_values(params, zh: jax.Array, key: jax.Array, cfg: TDMPCConfig) -> jax.Array:
    """The last term of Eq. 6 without its discount: ``min(Q1, Q2)(z_H, π(z_H))`` for each latent of ``zh``, π's
    action with ``min_std`` noise from ``key`` (TD-MPC)."""
    pc = cfg.planner
    model = TOLD(cfg.model, matmul=pc.matmul)
    # π's action is materialised before Q reads it: XLA:GPU otherwise fuses π's last layer (512 → 1, a reduction)
    # into the concatenation of Q's input, where each thread sums its 512 products alone — 3.8 s of a 21.1 s search
    # generation on the H100 (P = 256, K = 4, bfloat16); with the barrier 17.8 s. Values unchanged.
    a = jax.lax.optimization_barrier(model.apply(params, zh, pc.min_std, key, method=TOLD.pi))
    q1, q2 = model.apply(params, zh, a, method=TOLD.Q)
    return jnp.minimum(q1, q2)


def sequence_values(params, z: jax.Array, actions: jax.Array, key: jax.Array, cfg: TDMPCConfig) -> jax.Array:
    """Eq. 6 for each of the ``actions.shape[1]`` sequences ``actions`` (horizon, sequences, action_dim), all
    starting from the latent ``z``; the terminal action is π's with ``min_std`` noise from ``key`` (TD-MPC)."""
    zh, ret, disc = latent_rollout(params, jnp.broadcast_to(z, (actions.shape[1], z.shape[-1])), actions, cfg)
    return ret + disc * terminal_values(params, zh, key, cfg)


def elite_indices(value: jax.Array, num_elites: int) -> jax.Array:
    """The indices of the ``num_elites`` largest ``value``s, in ascending index order (not by rank).

    Why not ``top_k``'s order: the executed action is one elite drawn by weight, and a categorical draw maps a key
    to a position. In rank order two near-tied sequences swap positions when their values round differently (another
    runtime, another CPU), and the same key then executes a different elite: ONNX Runtime and IREE disagreed with
    JAX on 2 of 32 recorded steps by up to 0.03. In sample order a rounding difference only moves the weights by as
    much, so the draw is unchanged unless the elite *set* itself changes (0 of 32 steps).
    """
    return jnp.sort(jax.lax.top_k(value, num_elites)[1])


@partial(jax.jit, static_argnames=("cfg", "horizon"))
def plan(
    params,
    obs: jax.Array,
    state: PlannerState,
    key: jax.Array,
    cfg: TDMPCConfig,
    *,
    horizon: int | None = None,
    min_std: float | jax.Array | None = None,
    explore: bool | jax.Array = False,
) -> tuple[jax.Array, PlannerState]:
    """One MPPI step: ``(action, next_state)`` for one observation ``obs`` (28, 28, 9) uint8.

    Args:
      params: TOLD variables ``{"params": ...}``.
      obs: one stacked-frame observation (no batch axis; vmap for batches).
      state: the ``PlannerState`` from the previous step (``init_planner_state`` at an episode start).
      key: PRNG key.
      cfg: the agent config (static); ``cfg.planner`` sets the planner.
      horizon: planning horizon, at most ``cfg.planner.horizon`` (static; default the full horizon). TD-MPC's
        horizon schedule plans shorter horizons early in training.
      min_std: lower clamp of the sampling std (default ``cfg.planner.min_std``); TD-MPC clamps at its
        exploration schedule (0.5 → 0.05) while training. May be traced.
      explore: add Gaussian noise of the final std to the action (TD-MPC's training-mode exploration). May be
        traced, so collection and evaluation share one compiled planner.

    Returns:
      ``action`` of shape ``(action_dim,)`` in [-1, 1] and the next ``PlannerState``.
    """
    pc = cfg.planner
    model = TOLD(cfg.model, matmul=pc.matmul)  # the encoder's products are float32 whatever pc.matmul says
    h = pc.horizon if horizon is None else horizon
    if not 1 <= h <= pc.horizon:
        raise ValueError(f"horizon must be in [1, {pc.horizon}], got {h}")
    lower = pc.min_std if min_std is None else min_std
    n, n_pi, adim = pc.num_samples, pc.num_pi_trajs, cfg.model.action_dim
    k_pi, k_iters, k_pick, k_noise = jax.random.split(key, 4)

    def encode(o):
        return model.apply(params, o, method=TOLD.encode)

    def step(z, a):
        return model.apply(params, z, a, method=TOLD.next)

    def policy(z, k):
        return model.apply(params, z, pc.min_std, k, method=TOLD.pi)

    z = encode(obs)

    # Policy trajectories (TD-MPC samples them once per step, with the minimum std). Their latent rollout is the
    # same in every iteration (same z, same actions), so it is made once, here, where the actions are drawn; only
    # the terminal value (π's noisy action at z_H) is drawn again per iteration. TD-MPC's numbers, 25 of the 537
    # rolled-out rows fewer per iteration.
    def pi_body(carry, k):
        zt, ret, disc = carry
        a = policy(zt, k)
        zt, r = step(zt, a)
        return (zt, ret + disc * r, disc * pc.discount), a

    pi_init = (jnp.broadcast_to(z, (n_pi, z.shape[-1])), jnp.zeros(n_pi), jnp.ones(()))
    (pi_zh, pi_ret, _), pi_actions = jax.lax.scan(pi_body, pi_init, jax.random.split(k_pi, h))

    shifted = jnp.concatenate([state.mean[1:h], jnp.zeros((1, adim))], axis=0)
    mean0 = jnp.where(state.first, jnp.zeros_like(shifted), shifted)
    std0 = jnp.full((h, adim), pc.max_std)

    def iteration(carry, k):
        mean, std, _, _ = carry
        k_sample, k_value = jax.random.split(k)
        noise = jax.random.normal(k_sample, (h, n, adim))
        actions = jnp.clip(mean[:, None] + std[:, None] * noise, -1.0, 1.0)
        zh, ret, disc = latent_rollout(params, jnp.broadcast_to(z, (n, z.shape[-1])), actions, cfg)
        zh, ret = jnp.concatenate([zh, pi_zh]), jnp.concatenate([ret, pi_ret])
        actions = jnp.concatenate([actions, pi_actions], axis=1)
        value = jnp.nan_to_num(ret + disc * terminal_values(params, zh, k_value, cfg), nan=0.0)
        elite_idx = elite_indices(value, pc.num_elites)
        elite_value = value[elite_idx]
        elite_actions = actions[:, elite_idx]  # (h, elites, adim)
        score = jnp.exp(pc.temperature * (elite_value - elite_value.max()))
        score = score / score.sum()
        w = score[None, :, None]
        new_mean = jnp.sum(w * elite_actions, axis=1) / (score.sum() + 1e-9)
        new_std = jnp.sqrt(jnp.sum(w * (elite_actions - new_mean[:, None]) ** 2, axis=1) / (score.sum() + 1e-9))
        new_std = jnp.clip(new_std, lower, pc.max_std)
        mean = pc.momentum * mean + (1.0 - pc.momentum) * new_mean
        return (mean, new_std, score, elite_actions), None

    init = (mean0, std0, jnp.zeros(pc.num_elites), jnp.zeros((h, pc.num_elites, adim)))
    (mean, std, score, elite_actions), _ = jax.lax.scan(iteration, init, jax.random.split(k_iters, pc.iterations))

    pick = jax.random.categorical(k_pick, jnp.log(score))
    action = elite_actions[0, pick]
    noise = std[0] * jax.random.normal(k_noise, action.shape)
    action = jnp.clip(jnp.where(explore, action + noise, action), -1.0, 1.0)

    next_mean = jnp.concatenate([mean, jnp.zeros((pc.horizon - h, adim), mean.dtype)], axis=0)  # no scatter: ONNX
    return action, PlannerState(mean=next_mean, first=jnp.zeros_like(state.first))


@partial(jax.jit, static_argnames=("cfg",))
def policy_action(params, obs: jax.Array, cfg: TDMPCConfig) -> jax.Array:
    """The policy's deterministic action ``tanh(π(h(obs)))`` without planning (any leading batch shape)."""
    model = TOLD(cfg.model)
    z = model.apply(params, obs, method=TOLD.encode)
    return model.apply(params, z, method=TOLD.pi)


def plan_flops(cfg: TDMPCConfig, horizon: int | None = None) -> int:
    """Analytic FLOPs of one ``plan`` call (matrix products only; see ``model.forward_flops``).

    One encoder pass; the policy rollout (``num_pi_trajs`` × horizon × (pi + dynamics + reward)), once per plan;
    then per iteration the ``num_samples`` sampled sequences' rollouts (horizon × (dynamics + reward)) and the
    terminal pi + Q1 + Q2 of all ``num_samples + num_pi_trajs`` sequences.
    """
    f, pc = forward_flops(cfg.model), cfg.planner
    h = pc.horizon if horizon is None else horizon
    pi_rollout = pc.num_pi_trajs * h * (f["pi"] + f["dynamics"] + f["reward"])
    per_iteration = (pc.num_samples * h * (f["dynamics"] + f["reward"])
                     + (pc.num_samples + pc.num_pi_trajs) * (f["pi"] + f["q1"] + f["q2"]))
    return f["encoder"] + pi_rollout + pc.iterations * per_iteration
