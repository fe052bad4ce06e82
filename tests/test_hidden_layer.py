"""The planner's 16-bit hidden layer (``tdmpc.hidden_layer``): its arithmetic, its batching, and where its Hopper
kernel runs (lowered for CUDA here; run against the XLA arithmetic on a Hopper GPU)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from compact_jax.tdmpc import hidden_layer as hl
from compact_jax.tdmpc.hidden_layer import hidden_layer, reference


def _layer(key, rows_shape, k=51, n=512, batch=()):
    kx, kw, kb = jax.random.split(jax.random.key(key), 3)
    x = jax.random.normal(kx, (*batch, *rows_shape, k))
    w = jax.random.normal(kw, (*batch, k, n)) / np.sqrt(k)
    b = 0.3 * jax.random.normal(kb, (*batch, n))
    return x, w, b


@pytest.mark.parametrize("dtype", [jnp.bfloat16, jnp.float16])
def test_the_hidden_layer_rounds_its_operands_and_applies_elu_to_the_float32_sum(dtype):
    x, w, b = _layer(0, (8,), k=51, n=32)
    rounded = np.asarray(x.astype(dtype).astype(jnp.float32)) @ np.asarray(w.astype(dtype).astype(jnp.float32))
    y = rounded + np.asarray(b)
    want = np.where(y > 0, y, np.expm1(y))  # ELU of the float32 sum, then one rounding
    got = hidden_layer(x, w, b, dtype=dtype)
    assert got.dtype == dtype
    np.testing.assert_allclose(np.asarray(got, np.float32), np.asarray(jnp.asarray(want).astype(dtype), np.float32),
                               rtol=0, atol=float(jnp.finfo(dtype).eps) * 4)
    linear = hidden_layer(x, w, b, dtype=dtype, activation=None)
    assert float(jnp.min(linear)) < -0.5 and float(jnp.min(got)) >= -1.0  # ELU's floor, not the linear layer's
    with pytest.raises(ValueError, match="activation"):
        hidden_layer(x, w, b, dtype=dtype, activation="relu")


def test_vmapping_the_hidden_layer_over_rows_and_over_layers_equals_the_layer_per_example():
    x, w, b = _layer(1, (2, 16), k=20, n=24, batch=(3,))  # 3 controllers (layers) × 2 episodes × 16 rows
    per_example = np.stack([np.stack([np.asarray(reference(x[p, e], w[p], b[p], jnp.bfloat16, "elu"), np.float32)
                                      for e in range(2)]) for p in range(3)])
    layer = lambda xe, wp, bp: hidden_layer(xe, wp, bp, dtype=jnp.bfloat16)  # noqa: E731
    controllers_outside = jax.jit(jax.vmap(lambda xp, wp, bp: jax.vmap(lambda xe: layer(xe, wp, bp))(xp)))
    episodes_outside = jax.jit(jax.vmap(lambda xe: jax.vmap(layer)(xe, w, b), in_axes=1, out_axes=1))
    for got in (controllers_outside(x, w, b), episodes_outside(x)):
        np.testing.assert_array_equal(np.asarray(got, np.float32), per_example)
    # one input, many layers (x unbatched, the weights batched)
    got = jax.vmap(lambda wp, bp: layer(x[0, 0], wp, bp))(w, b)
    np.testing.assert_array_equal(np.asarray(got, np.float32), per_example_one := np.stack(
        [np.asarray(reference(x[0, 0], w[p], b[p], jnp.bfloat16, "elu"), np.float32) for p in range(3)]))
    assert per_example_one.shape == (3, 16, 24)


def _kernels_in(fn, *args) -> int:
    """How often ``fn``'s StableHLO for CUDA names a Mosaic GPU call (0: none; lowering needs no GPU)."""
    return jax.jit(fn).trace(*args).lower(lowering_platforms=("cuda",)).as_text().count("mosaic_gpu")


def test_the_kernel_runs_the_searchs_rollout_layers_and_xla_the_rest():
    # The search: a population of controllers (vmap over layers) × episodes (vmap over rows) × 512 samples each.
    x, w, b = _layer(2, (2, 512), batch=(2,))
    search = lambda use: jax.vmap(lambda xp, wp, bp: jax.vmap(  # noqa: E731
        lambda xe: hidden_layer(xe, wp, bp, dtype=jnp.bfloat16, use_kernel=use))(xp))
    assert _kernels_in(search(True), x, w, b) > 0
    assert _kernels_in(search(False), x, w, b) == 0
    # 537 rows per episode (the terminal value's: samples + policy sequences) fill no 128-row tile: XLA
    x537, _, _ = _layer(3, (2, 537), batch=(2,))
    assert _kernels_in(search(True), x537, w, b) == 0
    # a compacted controller's odd widths neither
    assert _kernels_in(lambda x, w, b: hidden_layer(x, w, b, dtype=jnp.bfloat16, use_kernel=True),
                       x[0, 0], w[0, :, :200], b[0, :200]) == 0


@pytest.mark.skipif(not hl.on_hopper(), reason="the Mosaic GPU kernel needs a Hopper GPU (sm_90)")
@pytest.mark.parametrize("k", [51, 512])
@pytest.mark.parametrize("dtype", [jnp.bfloat16, jnp.float16])
def test_the_kernel_computes_the_xla_arithmetic_on_a_hopper_gpu(k, dtype):
    x, w, b = _layer(4, (1024,), k=k, batch=(3,))
    kernel = jax.jit(jax.vmap(lambda xp, wp, bp: hidden_layer(xp, wp, bp, dtype=dtype, use_kernel=True)))
    xla = jax.jit(jax.vmap(lambda xp, wp, bp: hidden_layer(xp, wp, bp, dtype=dtype, use_kernel=False)))
    got, want = np.asarray(kernel(x, w, b), np.float32), np.asarray(xla(x, w, b), np.float32)
    # summation order and exp's rounding: at most one step of the 16-bit type apart, and rarely that
    step = float(jnp.finfo(dtype).eps)
    np.testing.assert_allclose(got, want, rtol=step, atol=step)
    assert np.mean(got != want) < 1e-3
