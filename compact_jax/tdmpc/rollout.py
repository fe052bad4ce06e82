"""Whole episodes of a controller in N parallel environments, as one ``lax.scan`` (jit at the edge).

A ``Controller`` is a pair of pure functions: ``init(num_envs) -> carry`` and
``act(env_states, carry, key) -> (actions (N, A), carry)`` where ``env_states`` is the batched environment state
(``state.obs``, ``state.info``, ...). ``random_controller``, ``planning_controller`` and ``policy_controller`` build
TD-MPC's; anything with the same shape (e.g. a scripted controller) runs through ``run_episodes`` too.
"""

from __future__ import annotations

from functools import partial
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from compact_jax.tdmpc.config import TDMPCConfig
from compact_jax.tdmpc.planner import init_planner_state, plan, policy_action


class Controller(NamedTuple):
    init: Callable[[int], Any]
    act: Callable[[Any, Any, jax.Array], tuple[jax.Array, Any]]


@struct.dataclass
class Episodes:
    """``N`` episodes of ``T`` steps: ``first_obs`` (N, H, W, 9) uint8, ``frames`` (T, N, H, W, 3) the newest frame
    of each later observation, ``actions`` (T, N, A), ``rewards`` (T, N) and ``returns`` (N,)."""

    first_obs: jax.Array
    frames: jax.Array
    actions: jax.Array
    rewards: jax.Array
    returns: jax.Array


def random_controller(action_dim: int) -> Controller:
    """Uniform random actions in [-1, 1] (TD-MPC's seed steps)."""

    def act(states, carry, key):
        n = states.obs.shape[0]
        return jax.random.uniform(key, (n, action_dim), minval=-1.0, maxval=1.0), carry

    return Controller(init=lambda n: (), act=act)


def planning_controller(
    params, cfg: TDMPCConfig, *, horizon: int | None = None, min_std=None, explore: bool = False
) -> Controller:
    """MPPI (``planner.plan``) in every environment, warm-started within each episode."""

    def act(states, carry, key):
        keys = jax.random.split(key, states.obs.shape[0])
        step = partial(plan, cfg=cfg, horizon=horizon, min_std=min_std, explore=explore)
        return jax.vmap(step, in_axes=(None, 0, 0, 0))(params, states.obs, carry, keys)

    return Controller(init=lambda n: init_planner_state(cfg, (n,)), act=act)


def policy_controller(params, cfg: TDMPCConfig) -> Controller:
    """The policy network alone, ``tanh(π(h(obs)))``."""

    def act(states, carry, key):
        return policy_action(params, states.obs, cfg), carry

    return Controller(init=lambda n: (), act=act)


def run_episodes(env, controller: Controller, key: jax.Array, num_envs: int) -> Episodes:
    """Run ``num_envs`` episodes of ``env.episode_length`` steps from independent random starts."""
    k_reset, k_steps = jax.random.split(key)
    states = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))
    first_obs = states.obs

    def body(carry, k):
        states, ctrl = carry
        actions, ctrl = controller.act(states, ctrl, k)
        states = jax.vmap(env.step)(states, actions)
        return (states, ctrl), (states.obs[..., -3:], actions, states.reward)

    _, (frames, actions, rewards) = jax.lax.scan(
        body, (states, controller.init(num_envs)), jax.random.split(k_steps, env.episode_length)
    )
    return Episodes(first_obs=first_obs, frames=frames, actions=actions, rewards=rewards, returns=rewards.sum(0))


@partial(jax.jit, static_argnames=("env", "cfg", "num_envs", "controller", "horizon", "explore"))
def agent_episodes(
    params,
    key: jax.Array,
    min_std=None,
    *,
    env,
    cfg: TDMPCConfig,
    num_envs: int,
    controller: str,
    horizon: int | None = None,
    explore: bool = False,
) -> Episodes:
    """Jitted ``run_episodes`` of the TD-MPC agent; ``controller`` is ``"plan"``, ``"policy"`` or ``"random"``."""
    if controller == "plan":
        ctrl = planning_controller(params, cfg, horizon=horizon, min_std=min_std, explore=explore)
    elif controller == "policy":
        ctrl = policy_controller(params, cfg)
    elif controller == "random":
        ctrl = random_controller(cfg.model.action_dim)
    else:
        raise ValueError(f"unknown controller {controller!r}; choose 'plan', 'policy' or 'random'")
    return run_episodes(env, ctrl, key, num_envs)


def returns_summary(returns) -> dict[str, float]:
    """Mean and (population) std of episode returns as plain floats."""
    r = jnp.asarray(returns, jnp.float32)
    return {"mean": float(r.mean()), "std": float(r.std())}
