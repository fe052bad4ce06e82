"""An exported controller in the closed loop: parity that means deployment.

A per-step bound on the planner's outputs is the wrong test of an export: float32 rounding of Eq. 6's values
(|V| ≈ 180, 2–3e-6 relative) is amplified by MPPI's exponential weights, so a correct export can move the planner's
mean by 1e-4 on some steps. What must match is the controller's *behaviour*: run the exported step — whatever
runtime executes it — as the controller of the real env, on the same verdict episodes as JAX
(``lyapunov.closed_loop.kicked_episode``: the task's start, the hold, the push), and compare the per-episode
verdicts and returns. Two correct runtimes part after a few steps, so ``experiments.export`` replays a start
whose first draws differ with rounding draws on both sides (its ``closed_loop_parity``).

``runtime_episode`` is ``kicked_episode`` with the control step in a host loop (one ``run(*inputs)`` call per
agent step, as a robot runs it): the env, the push and V's features are jitted, the controller is the runtime's.
The same keys drive every runtime (the planner's key of step ``t`` is ``split(key, length)[t]``), so two runtimes
differ only where their arithmetic does.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from compact_jax.envs.pendulum import PendulumSwingup
from compact_jax.tdmpc.controller import ControllerStep


def _key_data(keys: jax.Array) -> np.ndarray:
    if jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key):
        keys = jax.random.key_data(keys)
    return np.asarray(keys, np.uint32)


class EpisodeRunner:
    """The jitted pieces of a host-loop verdict episode on ``env``; ``features(state)`` what is kept per step
    (e.g. ``{"v", "angle", "velocity"}``)."""

    def __init__(self, env: PendulumSwingup, features: Callable[[Any], dict]):
        self.env = env
        self.reset = jax.jit(env.reset_to)
        self.step = jax.jit(env.step)
        self.features = jax.jit(features)

        def push(state, kick):  # kicked_episode's push: qvel jumps before the controller acts
            qvel = state.data.qvel + kick.astype(state.data.qvel.dtype)
            return state.replace(data=state.data.replace(qvel=qvel), info={**state.info, "angular_velocity": qvel[0]})

        self.push = jax.jit(push)

    def episode(self, step: ControllerStep, run: Callable, start, kick_step: int, kick: float, key: jax.Array,
                length: int) -> dict[str, np.ndarray]:
        """One episode (see the module docstring): numpy ``features`` (L+1 each), ``reward``, ``invalid`` (L,),
        and the ``actions`` (L, A) the runtime chose."""
        keys = _key_data(jax.random.split(key, length))
        state = self.reset(start[0], start[1])
        kept, rewards, invalid, actions = [self.features(state)], [], [], []
        inputs = step.initial_inputs(np.asarray(state.obs), keys[0])
        for t in range(length):
            if t == kick_step:
                state = self.push(state, jnp.asarray(kick, jnp.float32))
            outputs = [np.asarray(x) for x in run(*inputs)]
            action = outputs[0]
            state = self.step(state, jnp.asarray(action))
            kept.append(self.features(state))
            rewards.append(float(state.reward))
            invalid.append(bool(state.info["invalid_action"] > 0))
            actions.append(action)
            if t + 1 < length:
                inputs = step.next_inputs(inputs, outputs, np.asarray(state.obs), keys[t + 1])
        out = {k: np.stack([np.asarray(f[k]) for f in kept]) for k in kept[0]}
        out.update(reward=np.asarray(rewards, np.float32), invalid=np.asarray(invalid), actions=np.stack(actions))
        return out


def first_divergence(a: np.ndarray, b: np.ndarray, threshold: float) -> int | None:
    """The first step at which two action sequences ``(L, A)`` differ by more than ``threshold`` (``None``: never)."""
    over = np.flatnonzero(np.max(np.abs(np.asarray(a) - np.asarray(b)), axis=-1) > threshold)
    return int(over[0]) if over.size else None
