"""Replay buffer on real MJX episodes (exact frame-stack reconstruction, prioritised windows) and augmentation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from compact_jax.envs import PendulumSwingup
from compact_jax.tdmpc.augment import random_shift
from compact_jax.tdmpc.buffer import add_episodes, create_buffer, episode_frames, sample, update_priorities

HORIZON = 3


@pytest.fixture(scope="module")
def recorded():
    """Two real episodes with random actions, every observation kept (T + 1, N, 28, 28, 9)."""
    env = PendulumSwingup()

    @jax.jit
    def run(key):
        k0, k1 = jax.random.split(key)
        states = jax.vmap(env.reset)(jax.random.split(k0, 2))

        def body(s, k):
            a = jax.random.uniform(k, (2, 1), minval=-1, maxval=1)
            s = jax.vmap(env.step)(s, a)
            return s, (s.obs, a, s.reward)

        _, (obs, actions, rewards) = jax.lax.scan(body, states, jax.random.split(k1, env.episode_length))
        return jnp.concatenate([states.obs[None], obs]), actions, rewards

    obs, actions, rewards = run(jax.random.key(0))
    return env, obs, actions, rewards


def _filled(env, obs, actions, rewards, capacity_steps=None):
    buf = create_buffer(capacity_steps or 4 * env.episode_length, env.episode_length, env.observation_size, 1, HORIZON)
    frames = jax.vmap(lambda o, f: episode_frames(o, f, 3), in_axes=(0, 1))(obs[0], obs[1:, ..., -3:])
    return add_episodes(buf, frames, jnp.swapaxes(actions, 0, 1), jnp.swapaxes(rewards, 0, 1))


def test_windows_rebuild_the_environments_observations_exactly(recorded):
    env, obs, actions, rewards = recorded
    buf = _filled(env, obs, actions, rewards)
    assert int(buf.num_episodes) == 2
    batch = sample(buf, jax.random.key(1), 64, alpha=0.6, beta=0.4)
    assert batch.obs.shape == (HORIZON + 1, 64, 28, 28, 9) and batch.obs.dtype == jnp.uint8
    e, t = np.asarray(batch.episode), np.asarray(batch.step)
    assert np.all(t + HORIZON <= env.episode_length)
    o, a, r = np.asarray(obs), np.asarray(actions), np.asarray(rewards)
    for i in range(HORIZON + 1):
        np.testing.assert_array_equal(np.asarray(batch.obs[i]), o[t + i, e])
    for i in range(HORIZON):
        np.testing.assert_array_equal(np.asarray(batch.actions[i]), a[t + i, e])
        np.testing.assert_array_equal(np.asarray(batch.rewards[i]), r[t + i, e])
    np.testing.assert_array_equal(np.asarray(batch.weights), 1.0)  # all at the same (maximum) priority


def test_priorities_steer_sampling_and_new_episodes_enter_at_the_maximum(recorded):
    env, obs, actions, rewards = recorded
    buf = _filled(env, obs, actions, rewards)
    low = jnp.zeros(env.episode_length - HORIZON + 1, jnp.int32)
    steps = jnp.arange(env.episode_length - HORIZON + 1)
    buf = update_priorities(buf, low, steps, jnp.full(steps.shape, 1e-3))  # episode 0: tiny priority
    buf = update_priorities(buf, jnp.array([1]), jnp.array([7]), jnp.array([5.0]))
    batch = sample(buf, jax.random.key(2), 512, alpha=0.6, beta=0.4)
    assert np.mean(np.asarray(batch.episode) == 0) < 0.05
    assert float(batch.weights.max()) == 1.0 and float(batch.weights.min()) > 0.0
    # Episodes added later enter at the current maximum priority; the ring overwrites the oldest when full.
    buf = _filled(env, obs, actions, rewards, capacity_steps=2 * env.episode_length)
    buf = update_priorities(buf, jnp.array([1]), jnp.array([7]), jnp.array([5.0]))
    more = add_episodes(buf, buf.frames[:1], buf.actions[:1], buf.rewards[:1])
    assert int(more.num_added) == 3 and int(more.num_episodes) == 2
    np.testing.assert_allclose(float(more.priorities[0, 0]), 5.0 + 1e-6, rtol=1e-6)
    assert float(more.priorities[0, -1]) == 0.0  # no window starts in the last horizon - 1 steps


def test_random_shift_moves_whole_stacks_by_at_most_pad():
    obs = jax.random.randint(jax.random.key(3), (16, 28, 28, 9), 0, 256).astype(jnp.uint8)
    shifted = random_shift(jax.random.key(4), obs, pad=1)
    assert shifted.shape == obs.shape and shifted.dtype == jnp.uint8
    np.testing.assert_array_equal(np.asarray(random_shift(jax.random.key(4), obs, pad=0)), np.asarray(obs))
    padded = np.pad(np.asarray(obs), ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")
    for b in range(16):
        crops = [padded[b, i:i + 28, j:j + 28] for i in range(3) for j in range(3)]
        assert any(np.array_equal(np.asarray(shifted[b]), c) for c in crops)
