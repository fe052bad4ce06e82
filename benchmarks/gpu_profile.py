"""Where one search generation's device time goes: its kernels (XLA fusions, cuBLAS, Mosaic GPU), by total time.

    python -m benchmarks.gpu_profile --out DIR [--controller plan] [--population 256] [--episodes 4]
                                     [--matmul bfloat16] [--top 25]

Evaluates one generation of ``--population`` controllers (coefficients drawn near zero, ``--seed``) on
``--episodes`` episodes each, exactly as the search does (``search.evaluate.make_evaluator``): once to compile, once
timed, once under ``jax.profiler``. The trace's device events are summed by kernel name per device stream; the
names are the optimized HLO's fusions (``loop_…``, ``input_…``, ``gemm_fusion_…``), cuBLAS's and Mosaic GPU's
kernels (``body_mosaic_gpu_kernel``: ``tdmpc.hidden_layer``). This is how the 3.8 s of a 21.1 s H100 generation
spent in one concatenation fusion was found (``tdmpc.planner.terminal_values``). On a machine without a GPU the
host's XLA events are summed instead. Writes ``OUT/gpu_profile_<platform>.json`` and prints the top kernels.
"""

from __future__ import annotations

import collections
import glob
import os
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.timing import machine_info
from compact_jax.io import atomic_write_json
from compact_jax.search.evaluate import make_evaluator
from compact_jax.search.planners import agent_planner, planner_config, with_planner
from compact_jax.search.problem import load_problem
from compact_jax.streams import episode_keys
from compact_jax.tdmpc.config import MATMULS
from compact_jax.tdmpc.controller import CONTROLLERS, controller_kind
from experiments import cli


def build_parser():
    p = cli.parser("python -m benchmarks.gpu_profile", __doc__)
    p.add_argument("--controller", choices=CONTROLLERS, default="plan", help="the controller searched (default plan)")
    cli.add_positive(p, "--population", 256, "controllers P in the generation (default 256)")
    cli.add_positive(p, "--episodes", 4, "episodes K per controller (default 4)")
    p.add_argument("--matmul", choices=MATMULS, default=None,
                   help="with --controller plan: the planner MLPs' precision (default bfloat16, the GPU search's)")
    cli.add_positive(p, "--top", 25, "kernels listed per stream (default 25)")
    cli.add_checkpoint(p)
    cli.add_integrator(p, agent=True)
    cli.add_seed(p, help="seed of the coefficients and the episodes")
    cli.add_out(p, "gpu_profile_<platform>.json (benchmarks/results holds the committed ones)")
    return p


def kernel_times(xplane: str, top: int) -> dict:
    """Per device stream (or, without a device, per host line): total milliseconds and the ``top`` kernels as
    ``[name, calls, ms]``, from a profiler's ``.xplane.pb``."""
    from jax.profiler import ProfileData

    planes = list(ProfileData.from_file(xplane).planes)
    device = [pl for pl in planes if pl.name.startswith("/device:")]
    streams = {}
    for plane in device or [pl for pl in planes if pl.name.startswith("/host:")]:
        for line in plane.lines:
            if not device and line.name == "python":
                continue
            calls, ms = collections.Counter(), collections.Counter()
            for ev in line.events:
                calls[ev.name] += 1
                ms[ev.name] += ev.duration_ns / 1e6
            if ms:
                streams[f"{plane.name} | {line.name}"] = {
                    "total_ms": float(sum(ms.values())), "events": int(sum(calls.values())),
                    "top": [[name, calls[name], round(t, 3)] for name, t in ms.most_common(top)]}
    return streams


def run(args):
    plans = controller_kind(args.controller).plans
    if args.matmul is not None and not plans:
        raise ValueError("--matmul applies to --controller plan")
    matmul = (args.matmul or "bfloat16") if plans else "float32"
    cli.agent_env(args)  # checks the checkpoint before anything is built
    out = cli.out_dir(args)
    problem = load_problem(args.checkpoint, controller=args.controller)
    if plans:
        problem = with_planner(problem, planner_config("full", agent_planner(args.checkpoint), matmul))
    evaluate = make_evaluator(problem.params, problem.v_variables, episode_keys(args.seed, "search", args.episodes),
                              problem.setup)
    x = np.random.default_rng(args.seed).normal(0.02, 0.02, (args.population, problem.space.dim)).clip(0, 1)
    c = problem.space.coefficients(jnp.asarray(x, jnp.float32))
    jax.block_until_ready(evaluate(c))  # compile
    start = time.perf_counter()
    jax.block_until_ready(evaluate(c))
    generation_s = time.perf_counter() - start
    with tempfile.TemporaryDirectory() as trace_dir:
        with jax.profiler.trace(trace_dir):
            jax.block_until_ready(evaluate(c))
        traces = glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True)
        if not traces:
            raise cli.fail("jax.profiler wrote no trace (is another profiler session running?)")
        streams = kernel_times(traces[0], args.top)
    result = {"benchmark": "gpu_profile", **machine_info(), "controller": args.controller, "matmul": matmul,
              "population": args.population, "episodes": args.episodes, "seed": args.seed,
              "checkpoint": args.checkpoint, "generation_s": generation_s, "streams": streams}
    path = atomic_write_json(out / f"gpu_profile_{jax.devices()[0].platform}.json", result)
    print(f"one generation: {generation_s:.2f} s (P = {args.population}, K = {args.episodes}, {matmul})")
    for name, s in sorted(streams.items(), key=lambda kv: -kv[1]["total_ms"])[:3]:
        print(f"== {name}: {s['total_ms']:.1f} ms in {s['events']} events")
        for kernel, calls, ms in s["top"]:
            print(f"   {ms:10.1f} ms {calls:7d}x  {kernel[:100]}")
    print(f"wrote {path}")
    return result


main = cli.command(build_parser, run)


if __name__ == "__main__":
    main()
