"""An exported controller in the closed loop: parity that means deployment.

A per-step bound on the planner's outputs is the wrong test of an export: float32 rounding of Eq. 6's values
(|V| ≈ 180, 2–3e-6 relative) is amplified by MPPI's exponential weights, so a correct export can move the planner's
mean by 1e-4 on some steps. What must match is the controller's *behaviour*: run the exported step — whatever
runtime executes it — as the controller of the real env, on the same verdict episodes as JAX
(``lyapunov.closed_loop.branched_episode``: the task's start, the hold, then the pushes, each a branch from the held
state), and compare the per-episode verdicts and returns. Two correct runtimes part after a few steps, so ``experiments.export`` replays a start
whose first draws differ with rounding draws on both sides (its ``closed_loop_parity``).

``EpisodeRunner.episode`` is ``branched_episode`` with the control step in a host loop (one ``run(*inputs)`` call
per agent step, as a robot runs it): the env, the push and V's features are jitted, the controller is the
runtime's. The same keys drive every runtime (``branched_episode``'s), so two runtimes differ only where their
arithmetic does.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from compact_jax.envs.pendulum import PendulumSwingup
from compact_jax.lyapunov.closed_loop import push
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

        self.push = jax.jit(push)

    def _run(self, step: ControllerStep, run: Callable, state, inputs, keys, length: int) -> tuple:
        kept, rewards, invalid, actions = [], [], [], []
        outputs = None
        for t in range(length):
            if t > 0:
                inputs = step.next_inputs(inputs, outputs, np.asarray(state.obs), keys[t])
            outputs = [np.asarray(x) for x in run(*inputs)]
            state = self.step(state, jnp.asarray(outputs[0]))
            kept.append(self.features(state))
            rewards.append(float(state.reward))
            invalid.append(bool(state.info["invalid_action"] > 0))
            actions.append(outputs[0])
        return state, inputs, outputs, kept, rewards, invalid, actions

    def episode(self, step: ControllerStep, run: Callable, start, kicks, key: jax.Array, trunk_length: int,
                branch_length: int) -> dict[str, np.ndarray]:
        """One verdict episode (see the module docstring): the trunk's numpy ``features`` (Lt+1 each), ``reward``,
        ``invalid`` (Lt,), ``actions`` (Lt, A), and per push of ``kicks`` a branch from the trunk's last state:
        ``branch_<feature>`` (B, Lb+1), ``branch_reward``, ``branch_invalid`` (B, Lb), ``branch_actions`` (B, Lb, A)
        — ``VerdictTrace``'s fields plus the actions each runtime chose."""
        k_trunk, k_branches = jax.random.split(key)
        keys, branch_keys = _key_data(jax.random.split(k_trunk, trunk_length)), \
            _key_data(jax.random.split(k_branches, branch_length))
        state = self.reset(start[0], start[1])
        first = self.features(state)
        inputs = step.initial_inputs(np.asarray(state.obs), keys[0])
        held, inputs, outputs, kept, rewards, invalid, actions = self._run(step, run, state, inputs, keys,
                                                                           trunk_length)
        out = {k: np.stack([np.asarray(f[k]) for f in [first, *kept]]) for k in first}
        out.update(reward=np.asarray(rewards, np.float32), invalid=np.asarray(invalid), actions=np.stack(actions))
        branches = []
        for kick in np.asarray(kicks, np.float32):
            pushed = self.push(held, jnp.asarray(kick))
            b_inputs = step.next_inputs(inputs, outputs, np.asarray(pushed.obs), branch_keys[0])
            _, _, _, b_kept, b_rewards, b_invalid, b_actions = self._run(step, run, pushed, b_inputs, branch_keys,
                                                                         branch_length)
            branches.append((b_kept, b_rewards, b_invalid, b_actions))
        for k in first:
            out[f"branch_{k}"] = np.stack([np.stack([np.asarray(kept[-1][k])] + [np.asarray(f[k]) for f in b[0]])
                                           for b in branches])
        out.update(branch_reward=np.asarray([b[1] for b in branches], np.float32),
                   branch_invalid=np.asarray([b[2] for b in branches]),
                   branch_actions=np.stack([np.stack(b[3]) for b in branches]))
        return out


def first_divergence(a: np.ndarray, b: np.ndarray, threshold: float) -> int | None:
    """The first step at which two action sequences ``(L, A)`` differ by more than ``threshold`` (``None``: never)."""
    over = np.flatnonzero(np.max(np.abs(np.asarray(a) - np.asarray(b)), axis=-1) > threshold)
    return int(over[0]) if over.size else None
