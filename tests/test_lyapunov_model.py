"""The Lyapunov network: V >= 0 everywhere, V(z*) = 0 exactly, strictly positive away from z*, config checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from compact_jax.lyapunov.model import LyapunovConfig, LyapunovNet, init_lyapunov, lyapunov_value

CFG = LyapunovConfig.for_latent(6, hidden=(16, 16), features=8)
_FLOATS = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False, width=32)
_SCALES = st.floats(0.015625, 64.0, allow_nan=False, width=32)
_value = jax.jit(lambda variables, z: lyapunov_value(CFG, variables, z))


def _variables(seed, z_star, scale, bias_seed):
    variables = init_lyapunov(CFG, jax.random.key(seed), z_star, scale, out_scale=0.7)
    # Non-zero biases, as after training (they are initialised at zero).
    params = jax.tree.map(
        lambda x: x + jax.random.normal(jax.random.key(bias_seed), x.shape) if x.ndim == 1 else x,
        variables["params"],
    )
    return {**variables, "params": params}


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    bias_seed=st.integers(0, 2**31 - 1),
    z_star=arrays(np.float32, (6,), elements=_FLOATS),
    scale=arrays(np.float32, (6,), elements=_SCALES),
    z=arrays(np.float32, (5, 6), elements=_FLOATS),
)
def test_v_is_nonnegative_everywhere_and_exactly_zero_at_the_equilibrium(seed, bias_seed, z_star, scale, z):
    variables = _variables(seed, z_star, scale, bias_seed)
    v = np.asarray(_value(variables, jnp.asarray(z)))
    assert v.shape == (5,)
    assert np.all(np.isfinite(v)) and np.all(v >= 0.0)
    # Exactly zero at z*, alone or inside a batch.
    batch = np.concatenate([z, z_star[None]], axis=0)
    assert float(_value(variables, jnp.asarray(z_star))) == 0.0
    assert float(_value(variables, jnp.asarray(batch))[-1]) == 0.0
    # Strictly positive away from z* (the eps term bounds it from below).
    u = (z - z_star) / scale
    far = np.sum(u**2, axis=-1) > 1e-2
    assert np.all(v[far] >= 0.7 * CFG.eps * np.sum(u[far] ** 2, axis=-1) * (1 - 1e-4))


def test_any_batch_shape_and_constants_are_not_trainable():
    variables = init_lyapunov(CFG, jax.random.key(0), jnp.ones(6), jnp.full(6, 2.0))
    z = jax.random.normal(jax.random.key(1), (3, 4, 6))
    assert lyapunov_value(CFG, variables, z).shape == (3, 4)
    assert set(variables) == {"params", "constants"}
    assert set(variables["constants"]) == {"z_star", "scale", "out_scale"}
    grads = jax.grad(lambda p: jnp.sum(LyapunovNet(CFG).apply({**variables, "params": p}, z)))(variables["params"])
    assert jax.tree.structure(grads) == jax.tree.structure(variables["params"])


def test_bad_configs_and_inputs_are_refused():
    with pytest.raises(ValueError, match="eps"):
        LyapunovConfig(eps=0.0)
    with pytest.raises(ValueError, match="activation"):
        LyapunovConfig(activation="relu6")
    with pytest.raises(ValueError, match="shape"):
        init_lyapunov(CFG, jax.random.key(0), jnp.zeros(5))
    with pytest.raises(ValueError, match="scale"):
        init_lyapunov(CFG, jax.random.key(0), jnp.zeros(6), jnp.zeros(6))
    variables = init_lyapunov(CFG, jax.random.key(0), jnp.zeros(6))
    with pytest.raises(ValueError, match="latents of size 6"):
        lyapunov_value(CFG, variables, jnp.zeros((2, 5)))
    assert LyapunovConfig.from_dict(CFG.to_dict()) == CFG
    with pytest.raises(ValueError, match="LyapunovConfig"):
        LyapunovConfig.from_dict({"latent_dim": 6})
