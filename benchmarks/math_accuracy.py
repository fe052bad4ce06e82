"""The element-wise functions the controller calls, compiled by each runtime, against float64.

    python -m benchmarks.math_accuracy --out DIR [--formats onnx iree] [--points 200000] [--seed 0]

The planner's values pass through ELU (every MLP), tanh (π's squash, Q's input), LayerNorm's 1/√· and MPPI's
exp(τ·(V − V_max)) (Eq. 6 and the elite weights). A runtime that approximates one of them with a bias would shift
every plan the same way, unlike the unbiased rounding of reordered sums. This evaluates each function on
``--points`` float32 inputs drawn uniformly over the range the planner meets, with XLA (``jax.jit``, this CPU) and
each exported format, and reports the error against the float64 value of the same float32 input in float32 ulps
(the spacing at the true value): the largest, the mean absolute, and the mean signed (a bias). Writes
``OUT/math_accuracy.json`` and prints a table.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.timing import cpu_info, machine_info
from compact_jax.deploy.runtimes import (FORMAT_RUNTIMES, compile_iree, export_onnx, export_stablehlo, load_runtime,
                                         missing_runtimes)
from compact_jax.io import atomic_write_json
from experiments import cli

FORMATS = ("onnx", "iree")
# name: (the controller's function, its float64 truth, the input range the planner meets)
FUNCTIONS = {
    "exp": (jnp.exp, np.exp, (-30.0, 0.0)),  # MPPI's weights: τ·(V − V_max) ≤ 0
    "elu": (jax.nn.elu, lambda x: np.where(x > 0, x, np.expm1(x)), (-8.0, 8.0)),
    "tanh": (jnp.tanh, np.tanh, (-6.0, 6.0)),
    "rsqrt": (jax.lax.rsqrt, lambda x: 1.0 / np.sqrt(x), (1e-3, 1e3)),  # LayerNorm's 1/√(var + ε)
}


def build_parser():
    p = cli.parser("python -m benchmarks.math_accuracy", __doc__)
    p.add_argument("--formats", choices=FORMATS, nargs="+", default=list(FORMATS),
                   help="exported formats to compare beside XLA (default onnx iree)")
    cli.add_positive(p, "--points", 200_000, "float32 inputs per function (default 200000)")
    cli.add_seed(p)
    cli.add_out(p, "math_accuracy.json (benchmarks/results holds the committed one)")
    return p


def ulp_errors(got: np.ndarray, truth: np.ndarray) -> dict:
    """``got``'s error against ``truth`` (float64) in float32 ulps at the true value."""
    ulps = (np.asarray(got, np.float64) - truth) / np.spacing(np.abs(truth).astype(np.float32)).astype(np.float64)
    return {"max_ulp": float(np.max(np.abs(ulps))), "mean_abs_ulp": float(np.mean(np.abs(ulps))),
            "mean_signed_ulp": float(np.mean(ulps))}


def run(args):
    missing = missing_runtimes([FORMAT_RUNTIMES[f] for f in args.formats])
    if missing:
        raise ValueError(f"--formats {' '.join(args.formats)} needs {', '.join(missing)} (pip install -e '.[deploy]')")
    out = cli.out_dir(args)
    rng = np.random.default_rng(args.seed)
    rows = {}
    for name, (fn, truth_of, (lo, hi)) in FUNCTIONS.items():
        x = rng.uniform(lo, hi, args.points).astype(np.float32)
        truth = truth_of(x.astype(np.float64))
        exported = export_stablehlo(fn, x)
        build = {"onnx": lambda: export_onnx(fn, x), "iree": lambda: compile_iree(exported)}
        xla = np.asarray(jax.jit(fn)(x))
        rows[name] = {"range": [lo, hi], "xla": ulp_errors(xla, truth)}
        for fmt in args.formats:
            got = load_runtime(FORMAT_RUNTIMES[fmt], build[fmt]())(x)[0]
            rows[name][fmt] = {**ulp_errors(got, truth), "bitwise_equal_to_xla": bool(np.array_equal(got, xla))}
    result = {"benchmark": "math_accuracy", **machine_info(), **cpu_info(), "points": args.points, "seed": args.seed,
              "functions": rows}
    path = atomic_write_json(out / "math_accuracy.json", result)
    print(f"{args.points} float32 inputs per function, error against float64 in float32 ulps   [{result['cpu']}]")
    print(f"{'function':>8} {'runtime':>8} {'max':>7} {'mean |.|':>9} {'mean (bias)':>12} {'= XLA':>6}")
    for name, row in rows.items():
        for runtime in ("xla", *args.formats):
            r = row[runtime]
            same = "" if runtime == "xla" else ("yes" if r["bitwise_equal_to_xla"] else "no")
            print(f"{name:>8} {runtime:>8} {r['max_ulp']:>7.2f} {r['mean_abs_ulp']:>9.3f} "
                  f"{r['mean_signed_ulp']:>12.4f} {same:>6}")
    print(f"wrote {path}")
    return result


main = cli.command(build_parser, run)


if __name__ == "__main__":
    main()
