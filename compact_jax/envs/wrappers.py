"""Wrappers that let brax's trainers run the pendulum, as MuJoCo Playground's adapter does.

brax's ``VmapWrapper`` and ``EpisodeWrapper`` only touch ``obs``, ``reward``, ``done`` and ``info``, so they take our
``State`` as it is; brax's ``AutoResetWrapper`` swaps ``state.pipeline_state``, which a Playground-style state calls
``data`` — ``AutoResetWrapper`` below is the same logic on ``data``. ``wrap_for_brax_training`` is what brax's
``ppo.train(environment=env, wrap_env_fn=wrap_for_brax_training, ...)`` expects.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper
from brax.envs.base import Wrapper


class AutoResetWrapper(Wrapper):
    """Resets an environment to the state it started the episode in once ``done`` (on ``State.data``)."""

    def reset(self, rng: jax.Array):
        state = self.env.reset(rng)
        state.info["first_data"] = state.data
        state.info["first_obs"] = state.obs
        return state

    def step(self, state, action: jax.Array):
        if "steps" in state.info:
            state.info.update(steps=jnp.where(state.done, jnp.zeros_like(state.info["steps"]), state.info["steps"]))
        state = state.replace(done=jnp.zeros_like(state.done))
        state = self.env.step(state, action)

        def where_done(first, current):
            done = state.done
            if done.shape:
                done = jnp.reshape(done, [first.shape[0]] + [1] * (first.ndim - 1))
            return jnp.where(done, first, current)

        data = jax.tree.map(where_done, state.info["first_data"], state.data)
        obs = where_done(state.info["first_obs"], state.obs)
        return state.replace(data=data, obs=obs)


def wrap_for_brax_training(env, episode_length: int = 125, action_repeat: int = 1, **unused) -> Wrapper:
    """brax's training stack: vmap, episode bookkeeping (truncation at ``episode_length``), auto-reset.

    ``action_repeat`` here repeats *agent* steps (the env already repeats each action for 8 physics steps).
    Extra keyword arguments brax passes (e.g. ``randomization_fn``) are not supported and must be None.
    """
    bad = {k: v for k, v in unused.items() if v is not None}
    if bad:
        raise ValueError(f"wrap_for_brax_training does not support {sorted(bad)}")
    return AutoResetWrapper(EpisodeWrapper(VmapWrapper(env), episode_length, action_repeat))
