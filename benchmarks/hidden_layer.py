"""The planner's 16-bit hidden layer at the search's shapes: the Hopper kernel against XLA's same arithmetic.

    python -m benchmarks.hidden_layer --out DIR [--population 256] [--rows 2048] [--inputs 51 512] [--units 512]
                                      [--matmul bfloat16 float16] [--reps 30]

``tdmpc.hidden_layer`` computes ``ELU(x @ kernel + bias)`` from 16-bit operands with the bias and ELU on the float32
sums and one 16-bit store; on a Hopper GPU as one Pallas Mosaic GPU kernel per layer, elsewhere in XLA. In a search
generation each controller's rollouts pass ``rows = episodes × num_samples`` rows through layers of ``--inputs``
(51: the latent and the action, a first layer; 512: a second layer) to ``--units``, for ``--population``
controllers at once. This times one such layer both ways (median and fastest of ``--reps`` calls after warm-up),
with its FLOP rate, and how far the kernel's outputs are from XLA's in steps of the 16-bit type. On a machine
without a Hopper GPU only XLA is timed. Writes ``OUT/hidden_layer_<platform>.json`` and prints a table.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.timing import machine_info, time_calls
from compact_jax.io import atomic_write_json
from compact_jax.tdmpc import hidden_layer as hl
from compact_jax.tdmpc.model import REDUCED_DTYPES
from experiments import cli


def build_parser():
    p = cli.parser("python -m benchmarks.hidden_layer", __doc__)
    cli.add_positive(p, "--population", 256, "controllers (layers) per call (default 256, the GPU search's P)")
    cli.add_positive(p, "--rows", 2048, "rows per controller (default 2048: 4 episodes × 512 samples)")
    cli.add_positive(p, "--inputs", [51, 512], "input widths K to time (default 51 512)", nargs="+")
    cli.add_positive(p, "--units", 512, "output units N (default 512)")
    p.add_argument("--matmul", choices=tuple(REDUCED_DTYPES), nargs="+", default=["bfloat16"],
                   help="16-bit types to time (default bfloat16)")
    cli.add_positive(p, "--reps", 30, "timed calls per row, after 3 warm-up calls (default 30)")
    cli.add_seed(p)
    cli.add_out(p, "hidden_layer_<platform>.json (benchmarks/results holds the committed ones)")
    return p


def measure(args, k: int, matmul: str, use_kernel: bool, key) -> tuple[dict, np.ndarray]:
    dtype = REDUCED_DTYPES[matmul]
    kx, kw, kb = jax.random.split(key, 3)
    x = jax.random.normal(kx, (args.population, args.rows, k)).astype(dtype)
    w = jax.random.normal(kw, (args.population, k, args.units)) / np.sqrt(k)
    b = 0.3 * jax.random.normal(kb, (args.population, args.units))
    layer = jax.jit(jax.vmap(lambda xp, wp, bp: hl.hidden_layer(xp, wp, bp, dtype=dtype, use_kernel=use_kernel)))
    out = np.asarray(layer(x, w, b), np.float32)
    times = np.asarray(time_calls(lambda: layer(x, w, b).block_until_ready(), args.reps, 3)) * 1e3
    flops = 2 * args.population * args.rows * k * args.units
    row = {"inputs": k, "matmul": matmul, "impl": "mosaic_gpu_kernel" if use_kernel else "xla",
           "ms_median": float(np.median(times)), "ms_best": float(times.min()),
           "tflops_median": flops / float(np.median(times)) / 1e9}
    return row, out


def run(args):
    misfits = [k for k in args.inputs if not hl.fits(args.rows, k, args.units)]
    if misfits:  # XLA would run them on either side: a "kernel" row that is not one
        raise ValueError(f"--rows {args.rows} x --units {args.units} at --inputs {misfits} fill none of the kernel's "
                         f"tiles (rows a multiple of {hl.TILE_M}, units of 128 for K <= 64 and of 64 above)")
    out = cli.out_dir(args)
    hopper = hl.on_hopper()
    key = jax.random.key(args.seed)
    rows = []
    for matmul in args.matmul:
        for k in args.inputs:
            xla, reference = measure(args, k, matmul, False, key)
            rows.append(xla)
            if hopper:
                kernel, got = measure(args, k, matmul, True, key)
                step = float(jnp.finfo(REDUCED_DTYPES[matmul]).eps)
                kernel.update(speedup_over_xla=xla["ms_median"] / kernel["ms_median"],
                              max_difference_steps=float(np.max(np.abs(got - reference) / np.maximum(
                                  np.abs(reference), 1.0)) / step),
                              fraction_different=float(np.mean(got != reference)))
                rows.append(kernel)
    result = {"benchmark": "hidden_layer", **machine_info(), "population": args.population, "rows": args.rows,
              "units": args.units, "reps": args.reps, "seed": args.seed, "kernel_available": hopper, "results": rows}
    path = atomic_write_json(out / f"hidden_layer_{jax.devices()[0].platform}.json", result)
    print(f"P = {args.population}, {args.rows} rows, {args.units} units   [{jax.devices()[0].device_kind}]")
    print(f"{'matmul':>8} {'K':>4} {'impl':>18} {'ms (median)':>11} {'TFLOP/s':>8} {'vs XLA':>7}")
    for r in rows:
        print(f"{r['matmul']:>8} {r['inputs']:>4} {r['impl']:>18} {r['ms_median']:>11.3f} {r['tflops_median']:>8.1f} "
              f"{r.get('speedup_over_xla', 1.0):>6.2f}x")
    if not hopper:
        print("no Hopper GPU here: XLA only (the kernel needs sm_90)")
    print(f"wrote {path}")
    return result


main = cli.command(build_parser, run)


if __name__ == "__main__":
    main()
