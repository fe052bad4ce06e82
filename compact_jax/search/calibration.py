"""Calibration data for compensation and data-driven importance: what the dense agent sees in its own closed loop.

``dense_observations`` runs the dense policy (the controller the search prunes) from fixed random starts, regenerated
by seed, and keeps every observation (and the action taken there); ``calibrate_agent`` feeds them to
``compact_jax.pruning.calibrate`` through the function the controller computes:

- ``"policy"``: ``tanh(π(h(obs)))`` — encoder and pi;
- ``"plan"``: TD-MPC's value of an action sequence (``closed_loop.told_closed_loop_fn``: encoder, dynamics,
  reward, pi, Q) on the episode's own next actions — every component the planner reads, on the states the policy
  visits (the planner's sampled actions are wider; this is the distribution of the actions it executes).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from compact_jax.streams import episode_keys
from compact_jax.envs.pendulum import PendulumSwingup
from compact_jax.lyapunov.closed_loop import make_controller, trace_episode
from compact_jax.pruning import Calibration, GroupSet, calibrate
from compact_jax.search.closed_loop import told_closed_loop_fn
from compact_jax.tdmpc.config import TDMPCConfig
from compact_jax.tdmpc.model import TOLD
from compact_jax.tdmpc.planner import policy_action
from compact_jax.tdmpc.controller import controller_kind

CALIBRATION_STREAM = "agent_calibration"  # the calibration episodes' stream (``compact_jax.streams``)


@partial(jax.jit, static_argnames=("env", "cfg"))
def dense_observations(params, keys: jax.Array, *, env: PendulumSwingup, cfg: TDMPCConfig
                       ) -> tuple[jax.Array, jax.Array]:
    """``(obs (K·(T+1), H, W, C) uint8, action (K·(T+1), A))``: every state of ``K = len(keys)`` closed-loop
    episodes of the policy ``params`` (starts as ``lyapunov.closed_loop``'s), with the action it takes there."""
    act, carry = make_controller(params, cfg, "policy")

    def features(state):
        return {"obs": state.obs, "action": policy_action(params, state.obs, cfg)}

    def one(key):
        k_reset, k_act = jax.random.split(key)
        stacked, _ = trace_episode(env, act, carry, env.reset(k_reset), k_act, features)
        return stacked

    out = jax.vmap(one)(keys)
    return (out["obs"].reshape(-1, *out["obs"].shape[2:]), out["action"].reshape(-1, out["action"].shape[-1]))


def calibration_keys(seed: int, episodes: int) -> jax.Array:
    """The calibration episodes' keys: a stream of their own, disjoint from search, selection and verification."""
    if episodes < 1:
        raise ValueError(f"calibration needs at least one episode, got {episodes}")
    return episode_keys(seed, CALIBRATION_STREAM, episodes)


def calibration_function(cfg: TDMPCConfig, controller: str):
    """``(fn(params, *inputs), inputs_from(obs, action))``: the function of the controller ``controller`` to calibrate."""
    model = TOLD(cfg.model)
    if not controller_kind(controller).plans:  # the policy network alone
        return (lambda p, obs: model.apply(p, model.apply(p, obs, method="encode"), method="pi"),
                lambda obs, action: (obs,))
    fn = told_closed_loop_fn(model)

    def inputs(obs, action):  # the next two executed actions, (horizon, B, A) as fn wants, samples on axis 0
        nxt = jnp.concatenate([action[1:], action[-1:]])
        return obs, jnp.stack([action, nxt], axis=1)

    return (lambda p, obs, actions: fn(p, obs, jnp.swapaxes(actions, 0, 1))), inputs


def calibrate_agent(params, groups: GroupSet, cfg: TDMPCConfig, env: PendulumSwingup, controller: str, seed: int,
                    episodes: int = 32) -> Calibration:
    """The consumers' input moments of the controller ``controller`` on ``episodes`` dense closed-loop episodes."""
    obs, action = dense_observations(params, calibration_keys(seed, episodes), env=env, cfg=cfg)
    fn, inputs = calibration_function(cfg, controller)
    return calibrate(fn, params, *inputs(obs, action), groups=groups)
