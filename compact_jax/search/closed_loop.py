"""The closed-loop TOLD computation traced to find pruning groups (COM-PACT, Sec. "Component-Aware Pruning Groups").

Pruning groups must come from the loop the controller runs, not from one forward pass: in a latent rollout the
dynamics output is read by the same layers as the encoder's latent, so both join one coupling group. This is the
value TD-MPC's planner assigns to an action sequence (Hansen et al. 2022, Eq. 6),

    V = Σ_{t<H} γ^t R(z_t, a_t) + γ^H min(Q1, Q2)(z_H, π(z_H)),   z_0 = h(s),  z_{t+1} = d(z_t, a_t),

which uses every component (encoder, dynamics, reward, pi, q1, q2).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from compact_jax.tdmpc.config import ModelConfig
from compact_jax.tdmpc.model import TOLD


def told_closed_loop_fn(model: TOLD, horizon: int = 2, discount: float = 0.99):
    """``fn(params, obs, actions) -> V``: obs ``(B, H, W, C)`` uint8, actions ``(horizon, B, action_dim)``.

    ``model``: a ``TOLD`` or any Flax module with TOLD's methods ``encode``, ``next``, ``pi`` and ``Q``.
    """
    if horizon < 2:
        raise ValueError(f"horizon must be >= 2 so that the dynamics output reaches the heads, got {horizon}")

    def fn(params, obs: jax.Array, actions: jax.Array) -> jax.Array:
        z = model.apply(params, obs, method="encode")
        value = jnp.zeros(z.shape[:-1], z.dtype)
        for t in range(horizon):
            z, r = model.apply(params, z, actions[t], method="next")
            value = value + discount**t * r
        q1, q2 = model.apply(params, z, model.apply(params, z, method="pi"), method="Q")
        return value + discount**horizon * jnp.minimum(q1, q2)

    return fn


def told_example_inputs(cfg: ModelConfig, horizon: int = 2, batch: int = 1) -> tuple[jax.Array, jax.Array]:
    """Zero ``(obs, actions)`` of the shapes ``told_closed_loop_fn`` takes."""
    return (
        jnp.zeros((batch, *cfg.obs_shape), jnp.uint8),
        jnp.zeros((horizon, batch, cfg.action_dim), jnp.float32),
    )
