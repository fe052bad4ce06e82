"""A 16-bit hidden layer, ``act(x @ kernel + bias)``, in one pass over its output (the planner's 16-bit mode).

Arithmetic (every backend): the operands rounded to ``dtype`` (bfloat16 or float16), the products accumulated in
float32, the bias and the activation applied to the float32 sum, and the result rounded to ``dtype`` once.

Why its own kernel: on a GPU the planner's rollouts are bound by moving the (P·K·512) × 512 hidden activations
through memory, not by the products. XLA writes a layer's product, then reads and writes it again for the bias and
ELU (cuBLAS has no ELU epilogue, and XLA does not fuse one into its products). On a Hopper GPU (sm_90)
``hidden_layer`` is one Pallas Mosaic GPU kernel per layer instead: WGMMA products into a float32 accumulator in
registers, bias + ELU on the accumulator, one 16-bit store. Everywhere else, and where the rows or units do not fill
its tiles, XLA computes the same arithmetic (``reference``), so a run differs between backends by summation order
and ``exp``'s rounding only. Measured at the search's shapes (256 controllers × 2048 rows × 512 units, H100, against XLA's same
arithmetic; outputs bitwise XLA's there): the first layers (K = 51, padded to 64) 1.25 → 0.60 ms, the 512 × 512
layers 1.80 → 1.26 ms (``benchmarks.hidden_layer``, ``benchmarks/results/hidden_layer_h100.json``).

Batching: ``jax.vmap`` over rows only (the same layer for every row: one controller's episodes) merges them into
the kernel's rows; over layers too (a population of controllers) it becomes the kernel's batch axis. The search
vmaps controllers outside episodes (``lyapunov.closed_loop``), so both fold without copies; the other nesting
broadcasts the weights along the outer axis (correct, but a copy per call).

Where: the kernel is chosen when the *default* device is a Hopper GPU (``on_hopper``), at trace time; to compile a
16-bit model for the CPU on such a host, pass ``use_kernel=False`` (the exports compile the float32 model).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

TILE_M = 128  # rows per program: one warpgroup's WGMMA accumulator of TILE_M × tile_n float32
SWIZZLE = 128  # bytes: the tile_k of one 128-byte swizzled row of 16-bit operands (64 elements)
ACTIVATIONS = ("elu", None)


def _activate(y: jax.Array, activation: str | None) -> jax.Array:
    # ELU as max(y, 0) + (exp(min(y, 0)) - 1), in ops the Mosaic GPU lowering has (no expm1): near y = 0 the
    # subtraction keeps an absolute error of ~6e-8 (exp's rounding at 1), so a tiny negative ELU (|y| < 1e-4) is off
    # by more than its own 16-bit step, but by less than any unit's activation of typical size (0.01–1) moves.
    if activation == "elu":
        return jnp.maximum(y, 0.0) + (jnp.exp(jnp.minimum(y, 0.0)) - 1.0)
    return y


def reference(x: jax.Array, kernel: jax.Array, bias: jax.Array, dtype, activation: str | None) -> jax.Array:
    """The layer's arithmetic in XLA: ``x`` (..., K), ``kernel`` (K, N), ``bias`` (N,) → (..., N) in ``dtype``."""
    y = lax.dot_general(x.astype(dtype), kernel.astype(dtype), (((x.ndim - 1,), (0,)), ((), ())),
                        preferred_element_type=jnp.float32)
    return _activate(y + bias.astype(jnp.float32), activation).astype(dtype)


def _reference_batched(x, kernel, bias, dtype, activation):
    """``reference`` with a leading batch axis on all three arguments."""
    y = lax.dot_general(x.astype(dtype), kernel.astype(dtype), (((2,), (1,)), ((0,), (0,))),
                        preferred_element_type=jnp.float32)
    return _activate(y + bias.astype(jnp.float32)[:, None, :], activation).astype(dtype)


@functools.cache
def on_hopper() -> bool:
    """Whether the default device is an NVIDIA GPU of compute capability 9.x (WGMMA, TMA)."""
    device = jax.devices()[0]
    return device.platform == "gpu" and str(getattr(device, "compute_capability", "0")).startswith("9")


def _tile_n(k: int) -> int:
    # One K step (the first layers): 128 columns; a K loop: 64 (H100, 256 × 2048 × 512 × 512: 1.16 vs 1.21 ms at 128,
    # measured once while choosing the tiles).
    return 128 if k <= SWIZZLE // 2 else 64


def fits(m: int, k: int, n: int) -> bool:
    """Whether ``m`` rows × ``n`` units (``k`` inputs) fill the kernel's tiles."""
    return m % TILE_M == 0 and n % _tile_n(k) == 0


def _kernel_batched(x: jax.Array, kernel: jax.Array, bias: jax.Array, activation: str | None) -> jax.Array:
    """The Mosaic GPU kernel: ``x`` (B, M, K), ``kernel`` (B, K, N) in 16 bits, ``bias`` (B, N) float32 →
    (B, M, N) in ``x.dtype``. K is zero-padded to a multiple of 64 (a zero row adds nothing to the products)."""
    import jax.experimental.pallas as pl
    import jax.experimental.pallas.mosaic_gpu as plgpu

    dtype = x.dtype
    tile_k = SWIZZLE // jnp.dtype(dtype).itemsize
    pad = -x.shape[-1] % tile_k
    if pad:
        x = jnp.pad(x, ((0, 0), (0, 0), (0, pad)))
        kernel = jnp.pad(kernel, ((0, 0), (0, pad), (0, 0)))
    batch, m, k = x.shape
    n = kernel.shape[-1]
    tile_n, k_steps = _tile_n(k - pad), k // tile_k
    delay = 1 if k_steps > 1 else 0  # keep one WGMMA in flight; its operands' buffers are then released a step late
    transforms = (plgpu.TilingTransform((8, tile_k)), plgpu.SwizzleTransform(SWIZZLE))

    def body(x_gmem, w_gmem, b_gmem, out_gmem, out_smem, bias_smem, acc, bias_barrier):
        pb, pm, pn = lax.axis_index("b"), lax.axis_index("m"), lax.axis_index("n")
        columns = pl.ds(pn * tile_n, tile_n)
        plgpu.copy_gmem_to_smem(b_gmem.at[pb, columns], bias_smem, bias_barrier)

        def step(_, x_smem, w_smem):
            plgpu.wgmma(acc, x_smem, w_smem)
            plgpu.wgmma_wait(delay)

        plgpu.emit_pipeline(  # max_concurrent_steps: two K tiles in flight (capped at the step count)
            step,
            in_specs=[plgpu.BlockSpec((TILE_M, tile_k), lambda kk: (pm, kk), transforms=transforms,
                                      delay_release=delay),
                      plgpu.BlockSpec((tile_k, tile_n), lambda kk: (kk, pn), transforms=transforms,
                                      delay_release=delay)],
            grid=(k_steps,),
            max_concurrent_steps=2,
        )(x_gmem.at[pb], w_gmem.at[pb])
        plgpu.wgmma_wait(0)
        plgpu.barrier_wait(bias_barrier)
        b = plgpu.load(bias_smem, (), layout=plgpu.Layout.WGMMA.reduce(0))  # (): jax 0.10 needs the index
        out_smem[...] = _activate(acc[...] + lax.broadcast_in_dim(b, (TILE_M, tile_n), [1]), activation).astype(dtype)
        plgpu.commit_smem()
        plgpu.copy_smem_to_gmem(out_smem, out_gmem.at[pb, pl.ds(pm * TILE_M, TILE_M), columns])
        plgpu.wait_smem_to_gmem(0)

    return plgpu.kernel(
        body,
        out_type=jax.ShapeDtypeStruct((batch, m, n), dtype),
        scratch_types=[plgpu.SMEM((TILE_M, tile_n), dtype, transforms=transforms),
                       plgpu.SMEM((tile_n,), jnp.float32),
                       plgpu.ACC((TILE_M, tile_n), jnp.float32),
                       plgpu.Barrier(num_arrivals=1)],
        grid=(batch, m // TILE_M, n // tile_n),
        grid_names=("b", "m", "n"),
    )(x, kernel, bias)


def _all_batched(axis_size: int, in_batched, *args) -> list[jax.Array]:
    """A vmap rule's arguments with the unbatched ones broadcast along the new leading axis."""
    return [a if batched else jnp.broadcast_to(a, (axis_size, *a.shape)) for a, batched in zip(args, in_batched)]


def _batched(x, kernel, bias, dtype, activation, use_kernel):
    """``(B, M, K), (B, K, N), (B, N) → (B, M, N)``; vmapping it again folds the new axis into B."""

    @jax.custom_batching.custom_vmap
    def layer(x, kernel, bias):
        _, m, k = x.shape
        if use_kernel and fits(m, k, kernel.shape[-1]):
            return _kernel_batched(x.astype(dtype), kernel.astype(dtype), bias.astype(jnp.float32), activation)
        return _reference_batched(x, kernel, bias, dtype, activation)

    @layer.def_vmap
    def _(axis_size, in_batched, x, kernel, bias):
        merged = _batched(*(a.reshape(axis_size * a.shape[1], *a.shape[2:])
                            for a in _all_batched(axis_size, in_batched, x, kernel, bias)),
                          dtype, activation, use_kernel)
        return merged.reshape(axis_size, -1, *merged.shape[1:]), True

    return layer(x, kernel, bias)


def hidden_layer(x: jax.Array, kernel: jax.Array, bias: jax.Array, *, dtype, activation: str | None = "elu",
                 use_kernel: bool | None = None) -> jax.Array:
    """``activation(x @ kernel + bias)`` of a 16-bit hidden layer (the module docstring's arithmetic).

    Args:
      x: inputs (..., K), any float dtype (rounded to ``dtype``).
      kernel, bias: the layer's ``(K, N)`` weights and ``(N,)`` bias (float32 params).
      dtype: ``jnp.bfloat16`` or ``jnp.float16``: the operands' and the output's type.
      activation: ``"elu"`` or ``None``.
      use_kernel: run the Mosaic GPU kernel where the shapes fill its tiles (default: on a Hopper GPU).
    Returns:
      ``(..., N)`` in ``dtype``.
    """
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {ACTIVATIONS}, got {activation!r}")
    use = on_hopper() if use_kernel is None else use_kernel

    @jax.custom_batching.custom_vmap
    def layer(rows, kernel, bias):
        if use and fits(rows.shape[0], rows.shape[1], kernel.shape[-1]):
            return _batched(rows[None], kernel[None], bias[None], dtype, activation, True)[0]
        return reference(rows, kernel, bias, dtype, activation)

    @layer.def_vmap
    def _(axis_size, in_batched, rows, kernel, bias):
        if not (in_batched[1] or in_batched[2]):  # one layer for all: the new axis is more rows
            out = layer(rows.reshape(-1, rows.shape[-1]), kernel, bias)
            return out.reshape(axis_size, -1, out.shape[-1]), True
        return _batched(*_all_batched(axis_size, in_batched, rows, kernel, bias), dtype, activation, use), True

    lead = x.shape[:-1]
    return layer(x.reshape(-1, x.shape[-1]), kernel, bias).reshape(*lead, kernel.shape[-1])
