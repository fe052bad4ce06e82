"""TD-MPC's controllers in the shared closed-loop rollout (``compact_jax.envs.rollout.episode``).

Controllers follow ``envs.rollout``'s contract, ``act(carry, state, key) -> (action, carry)`` for one environment:
``controller.plan_act`` carries the planner's ``PlannerState``, ``controller.policy_act`` and ``random_act`` carry nothing.
``agent_episodes`` runs whole episodes of one of them in parallel environments (vmapped over start keys) as one
jitted ``lax.scan``, and keeps what the replay buffer needs.
"""

from __future__ import annotations

from functools import partial

import jax
from flax import struct

from compact_jax.envs.rollout import episode
from compact_jax.tdmpc.config import TDMPCConfig
from compact_jax.tdmpc.controller import controller_kind

@struct.dataclass
class Episodes:
    """``N`` episodes of ``T`` steps: ``first_obs`` (N, H, W, 9) uint8, ``frames`` (N, T, H, W, 3) the newest frame
    of every later observation, ``actions`` (N, T, A), ``rewards`` (N, T) and ``returns`` (N,)."""

    first_obs: jax.Array
    frames: jax.Array
    actions: jax.Array
    rewards: jax.Array
    returns: jax.Array


def random_act(action_dim: int):
    """Uniform random actions in [-1, 1] (TD-MPC's seed steps)."""

    def act(carry, state, key):
        return jax.random.uniform(key, (action_dim,), minval=-1.0, maxval=1.0), carry

    return act


def agent_controller(params, cfg: TDMPCConfig, controller: str, *, min_std=None, explore=False,
                     horizon: int | None = None):
    """``(act, initial carry)`` of the agent as ``controller``: a registered kind (``controller.CONTROLLERS``) or
    ``"random"``."""
    if controller == "random":
        return random_act(cfg.model.action_dim), ()
    return controller_kind(controller).make_act(params, cfg, horizon=horizon, min_std=min_std, explore=explore)


def _record(state, action):
    return {"frame": state.obs[..., -3:], "action": action, "reward": state.reward}


@partial(jax.jit, static_argnames=("env", "cfg", "controller", "horizon"))
def agent_episodes(
    params,
    keys: jax.Array,
    min_std=None,
    explore=False,
    *,
    env,
    cfg: TDMPCConfig,
    controller: str,
    horizon: int | None = None,
) -> Episodes:
    """One episode of the agent per key in ``keys`` (N keys → N parallel environments).

    Episode ``i`` starts from ``env.reset(split(keys[i])[0])``, as ``envs.rollout.episode(env, ..., keys[i])`` does,
    so every controller evaluated with the same keys starts from the same states. ``controller`` is ``"plan"``,
    ``"policy"`` or ``"random"``. ``min_std`` and ``explore`` are traced (see ``planner.plan``), so training
    collection and evaluation with the same planner, horizon and number of environments share one compiled
    function.
    """
    act, carry = agent_controller(params, cfg, controller, min_std=min_std, explore=explore, horizon=horizon)

    def one(k):
        k_reset, k_run = jax.random.split(k)
        start = env.reset(k_reset)
        total, trace = episode(env, act, carry, k_run, initial_state=start, observe=_record)
        return start.obs, trace, total

    first_obs, trace, returns = jax.vmap(one)(keys)
    return Episodes(first_obs=first_obs, frames=trace["frame"], actions=trace["action"],
                    rewards=trace["reward"], returns=returns)

