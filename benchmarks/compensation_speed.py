"""What compensation and fine-tuning cost: calibration, ranking, the per-candidate refit and distillation steps.

    python -m benchmarks.compensation_speed --out benchmarks/results [--population 32] [--finetune-steps 40]

On the shipped agent (policy controller unless ``--controller plan``): the calibration of ``--calibration-episodes``
dense closed-loop episodes (``search.calibration.calibrate_agent``: the rollout plus the moments of every layer that
reads a unit), the unit ranking of each data-driven importance (``obs`` is a greedy elimination), ``prepare`` of the
least-squares refit, and, per CMA-ES generation, the compensated population at the dense shapes
(``search.evaluate.population``, ``--population`` candidates at the uniform coefficient of 10 % sparsity) next to
the plain masked one — the refit's overhead in a generation. Then fine-tuning (``search.finetune``) of the 10 %
controller for ``--finetune-steps`` steps at each ``--batch-size``: distillation steps per second, collections
included (the first chunk, which compiles, is reported apart). Writes ``compensation_speed_<platform>.json``.
"""

from __future__ import annotations

import os
import time

import jax
import numpy as np

from benchmarks.timing import machine_info
from compact_jax.io import atomic_write_json
from compact_jax.pruning import prepare, rank
from compact_jax.pruning.importance import DATA_METHODS
from compact_jax.search.calibration import calibrate_agent
from compact_jax.search.evaluate import population
from compact_jax.search.finetune import FinetuneConfig, finetune_pruned
from compact_jax.search.problem import load_problem
from compact_jax.tdmpc.controller import CONTROLLERS
from experiments import cli
from compact_jax.search.problem import uniform_coefficients


def build_parser():
    p = cli.parser("python -m benchmarks.compensation_speed", __doc__)
    cli.add_positive(p, "--population", 32, f"candidates per generation (default 32, the cpu preset; at most "
                                             f"{cli.POPULATION_MAX})", maximum=cli.POPULATION_MAX)
    cli.add_positive(p, "--calibration-episodes", 32, "calibration episodes (default 32, the searches' default)")
    cli.add_positive(p, "--finetune-steps", 40, "distillation steps timed per batch size (default 40)", minimum=2)
    cli.add_positive(p, "--batch-size", [128, 256], f"distillation batch sizes (default 128 256; at most "
                                                    f"{cli.BATCH_SIZE_MAX})", nargs="+", maximum=cli.BATCH_SIZE_MAX)
    p.add_argument("--controller", choices=CONTROLLERS, default="policy", help="the controller (default policy)")
    cli.add_checkpoint(p)
    cli.add_seed(p)
    cli.add_out(p, "compensation_speed_<platform>.json (benchmarks/results holds the committed ones)")
    return p


def _timed(fn, repeats: int = 3) -> tuple[float, float]:
    """(first call, median of the next ``repeats``) in seconds, blocking on the result."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return first, float(np.median(times))


def run(args):
    problem = load_problem(args.checkpoint, controller=args.controller, compensation="lstsq", importance="l2",
                           calibration_episodes=args.calibration_episodes, seed=args.seed)
    out = cli.out_dir(args)
    groups, params = problem.groups, problem.params
    t0 = time.perf_counter()
    cal = calibrate_agent(params, groups, problem.cfg, problem.setup.env, args.controller, args.seed,
                          args.calibration_episodes)
    calibration_s = time.perf_counter() - t0  # compiled already by load_problem: rollout + moments
    ranking = {}
    for method in DATA_METHODS:
        t0 = time.perf_counter()
        rank(groups, params, method, calibration=cal)
        ranking[method] = round(time.perf_counter() - t0, 3)
    t0 = time.perf_counter()
    comp = prepare(groups, cal, "lstsq")
    prepare_s = time.perf_counter() - t0
    c = uniform_coefficients(problem, 0.10)
    cs = np.repeat(c[None], args.population, axis=0)
    lstsq = _timed(lambda: population(cs, params, comp, groups))
    masked = _timed(lambda: population(cs, params, None, groups))
    rows = []
    for batch in args.batch_size:
        config = FinetuneConfig(steps=args.finetune_steps, batch_size=batch,
                                collect_every=max(1, args.finetune_steps // 2))
        tuned = finetune_pruned(problem, c, config, args.seed, None, progress=False)
        chunks = [r["wall_s"] for r in tuned.log["rows"]]
        rows.append({"batch_size": batch, "steps": args.finetune_steps, "first_chunk_s": chunks[0],
                     "steps_per_s": round(config.collect_every * (len(chunks) - 1) / sum(chunks[1:]), 2)})
    device = jax.devices()[0]
    result = {"benchmark": "compensation_speed", **machine_info(),
              "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None,
              "controller": args.controller,
              "calibration": {"episodes": args.calibration_episodes, "wall_s": round(calibration_s, 2),
                              "rows": {cn.kernel: r for cn, r in zip(cal.consumers, cal.rows)}},
              "ranking_s": ranking, "prepare_lstsq_s": round(prepare_s, 3),
              "population": {"candidates": args.population, "lstsq_first_s": round(lstsq[0], 2),
                             "lstsq_s": round(lstsq[1], 4), "masked_s": round(masked[1], 4)},
              "finetune": rows}
    path = atomic_write_json(out / f"compensation_speed_{device.platform}.json", result)
    print(f"calibration ({args.calibration_episodes} episodes): {calibration_s:.1f} s; ranking: {ranking}; "
          f"prepare lstsq: {prepare_s:.2f} s")
    print(f"population of {args.population}: lstsq {lstsq[1] * 1e3:.0f} ms vs masked {masked[1] * 1e3:.0f} ms "
          f"(first lstsq call {lstsq[0]:.1f} s)")
    for r in rows:
        print(f"fine-tuning, batch {r['batch_size']}: {r['steps_per_s']:.2f} steps/s (first chunk {r['first_chunk_s']:.1f} s)")
    print(f"wrote {path}")
    return result


main = cli.command(build_parser, run)


if __name__ == "__main__":
    main()
