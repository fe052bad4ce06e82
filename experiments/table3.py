"""COM-PACT's Table 3 and Fig. 3: return and stability at sparsity levels from 0 to past the stability boundary,
and V(t) along the episodes at each level.

    python -m experiments.table3 --out experiments/results/plan [--controller plan] [--planner full]
        [--sparsities 0,5,10,15,20,30] [--groups 'dynamics/*' 'reward/*' 'q1/*' 'q2/*'] [--episodes 5]
        [--searched OUT/sparsity_target/results.json OUT/stability_boundary/results.json]

Each level prunes the ``--groups`` (shell patterns of group names; default every group the controller's search
sets) with one uniform coefficient, the smallest that reaches the level (``search.problem.uniform_coefficients``,
as Experiment II's uniform sweep), pruned the way the searches prune (``--compensation``, default lstsq, and
``--importance``, default obs, calibrated on ``--calibration-episodes`` dense episodes), and runs that controller and
the dense one on
``--episodes`` fresh starts of the ``evaluation`` stream (one vmapped closed-loop call, the dense controller first;
``--planner full``, the agent's planner, by default). A level is ``stable`` when the controller is V-certified in
every episode in which V certifies the dense one. ``--searched`` adds the controllers that coefficient searches
verified, as their ``results.json`` reports them (not re-run: their numbers are their verification's), so the
table holds the paper's searched rows beside the uniform ones.

Writes ``results.json`` (everything), ``table3.json`` (rows of ``sparsity``, ``coefficients``, ``return_mean``,
``stable``, sorted by sparsity) and ``lyapunov_by_sparsity.png`` (Fig. 3's form: V(t) and |angle| per uniform
level). Costs (levels + 1) × episodes controller-episodes: with the full planner ≈ 45 s each on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from compact_jax.io import atomic_write_json
from compact_jax.lyapunov.metrics import controller_entry
from compact_jax.pruning import sparsity
from compact_jax.search.planners import PLANNERS, agent_planner, planner_config, planner_entry
from compact_jax.search.problem import Layout, Problem, load_problem
from compact_jax.search.select import judge
from compact_jax.streams import episode_keys

EVALUATION_STREAM = "evaluation"
from compact_jax.tdmpc.config import MATMULS
from compact_jax.tdmpc.controller import CONTROLLERS, controller_kind
from experiments import cli
from compact_jax.search.problem import matching_groups, uniform_coefficients
from experiments.plots import plot_v_traces

DEFAULT_SPARSITIES = "0,5,10,15,20,30"


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser("python -m experiments.table3", __doc__)
    cli.add_out(p, "results.json, table3.json, lyapunov_by_sparsity.png")
    cli.add_seed(p, help="seed of the episode starts (the evaluation stream)")
    cli.add_checkpoint(p, "dense TD-MPC agent (default: the shipped agent)")
    cli.add_integrator(p, agent=True)
    p.add_argument("--lyapunov", default=None, help="its Lyapunov function (default: <checkpoint>/lyapunov)")
    p.add_argument("--controller", choices=CONTROLLERS, default="plan",
                   help="plan (default: the MPPI planner, every component group) or policy (encoder and pi groups)")
    p.add_argument("--planner", choices=PLANNERS, default="full",
                   help="with --controller plan: the agent's planner (full, default) or PlannerConfig.light()")
    p.add_argument("--matmul", choices=MATMULS, default="float32", help="the planner MLPs' matmul precision")
    p.add_argument("--sparsities", type=cli.percentages("--sparsities"),
                   default=cli.percentages("--sparsities")(DEFAULT_SPARSITIES),
                   help=f"levels (%% of TOLD's parameters, comma-separated; default {DEFAULT_SPARSITIES})")
    p.add_argument("--groups", nargs="+", default=None,
                   help="shell patterns of the groups the uniform coefficient prunes (default: every group the "
                        "controller's search sets)")
    p.add_argument("--searched", nargs="+", default=[],
                   help="results.json of coefficient searches whose verified controllers join the table")
    cli.add_positive(p, "--episodes", 5, "fresh episodes per level (default 5)")
    p.add_argument("--max-coefficient", type=cli.number(float, above=0, maximum=1), default=0.95,
                   help="largest coefficient a level may need (default 0.95)")
    cli.add_pruning_args(p)
    return p


def searched_rows(paths: list[str], problem: Problem | Layout) -> list[dict]:
    """The verified controllers of coefficient searches, as their results.json report them."""
    rows = []
    for path in paths:
        try:
            result = json.loads(Path(path).read_text())
            coefficients = {name: float(result["coefficients"][name]) for name in (g.name for g in problem.groups)}
            row = {"source": f"searched ({result['experiment']})", "results": cli.display_path(path),
                   "sparsity": float(result["sparsity"]), "coefficients": coefficients,
                   "return_mean": float(result["return_mean"] if result["return_mean"] is not None
                                        else result["verification"]["return_mean"]),
                   "stable": bool(result["stable"]), "dense_return_mean": result.get("dense_return_mean"),
                   "episodes": (result.get("confirmation") or result["verification"])["episodes"],
                   "evaluated_with": result.get("verified_with")}
        except FileNotFoundError:
            raise FileNotFoundError(f"--searched: no results file {path!r}") from None
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"--searched {path!r} is not the results.json of a coefficient search of these groups "
                             f"({e!r})") from None
        rows.append(row)
    return rows


def run(args) -> dict:
    started = time.perf_counter()
    targets = sorted(set(args.sparsities))
    pruned_targets = [t for t in targets if t > 0]
    if not pruned_targets:
        raise ValueError("--sparsities needs at least one level above 0 (the dense controller always runs)")
    if not controller_kind(args.controller).plans and (args.planner, args.matmul) != ("full", "float32"):
        raise ValueError("--planner and --matmul need --controller plan")
    cli.agent_env(args)  # refuses an --integrator other than the agent's
    planner = planner_config(args.planner, agent_planner(args.checkpoint), args.matmul) \
        if controller_kind(args.controller).plans else None

    def levels_and_searched(pb) -> tuple[list[str], list, list[dict]]:  # a Layout before the calibration, then
        names = matching_groups(pb, args.groups, "--groups")                # the Problem
        return names, [uniform_coefficients(pb, t, names) for t in pruned_targets], searched_rows(args.searched, pb)

    problem = load_problem(args.checkpoint, args.lyapunov, args.controller, args.importance, args.max_coefficient,
                           planner, compensation=args.compensation, ridge=args.ridge,
                           calibration_episodes=args.calibration_episodes, seed=args.seed, check=levels_and_searched)
    names, cs, extra = levels_and_searched(problem)
    out = cli.out_dir(args)

    judgement = judge(problem, cs, episode_keys(args.seed, EVALUATION_STREAM, args.episodes))
    raw = {**judgement.raw, "sparsity": [0.0] + [float(sparsity(problem.groups, problem.params, c)) for c in cs]}
    certified = np.asarray(raw["per_episode"]["stable"][0]).astype(bool)
    levels = [(0.0, np.zeros(len(problem.groups), np.float32), 0)] + [(t, c, i + 1) for i, (t, c) in
                                                                      enumerate(zip(pruned_targets, cs))]
    rows = []
    for target, c, i in levels:
        m = controller_entry(raw["aggregate"], i)
        on_certified = float(np.asarray(raw["per_episode"]["stable"][i])[certified].mean()) if certified.any() \
            else None
        rows.append({"source": "dense" if i == 0 else "uniform", "target": target,
                     "sparsity": float(raw["sparsity"][i]),
                     "coefficients": {g.name: float(c[k]) for k, g in enumerate(problem.groups)},
                     "return_mean": m["return_mean"], "return_std": float(np.std(raw["per_episode"]["return"][i])),
                     "stable": on_certified is not None and on_certified >= 1.0,
                     "stable_on_dense_certified": on_certified, "stable_fraction": m["stable_fraction"],
                     "angle_settled_fraction": m["angle_settled_fraction"], "violations": m["violations"]})
    if 0.0 not in targets:
        rows = rows[1:]  # the dense controller ran as the reference only
    table = sorted([{k: r[k] for k in ("source", "sparsity", "coefficients", "return_mean", "stable")}
                    for r in rows + extra], key=lambda r: r["sparsity"])
    stable_levels = [r["sparsity"] for r in rows if r["stable"]]
    result = {
        "experiment": "table3", "seed": args.seed, "controller": args.controller,
        "checkpoint": cli.display_path(problem.checkpoint), "evaluated_with": planner_entry(problem, args.planner),
        "episodes": args.episodes, "seed_stream": EVALUATION_STREAM,
        "dense_certified_episodes": int(certified.sum()), "uniform_groups": names, "importance": args.importance,
        "compensation": args.compensation,
        "rows": rows, "searched_rows": extra, "table": table,
        "uniform_max_stable_sparsity": max(stable_levels) if stable_levels else None,
        "wall_s": round(time.perf_counter() - started, 1),
    }
    atomic_write_json(out / "results.json", result)
    atomic_write_json(out / "table3.json", {"controller": args.controller, "evaluated_with": result["evaluated_with"],
                                            "episodes": args.episodes, "rows": table})
    _plot(out / "lyapunov_by_sparsity.png", raw, levels, args)
    print(f"{'source':<28} {'sparsity':>9} {'return':>7} {'stable':>7}")
    for r in table:
        print(f"{r['source']:<28} {100 * r['sparsity']:>8.2f}% {r['return_mean']:>7.1f} {str(r['stable']):>7}")
    return result


def _plot(path: Path, raw: dict, levels, args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = plt.get_cmap("viridis")(np.linspace(0.0, 0.9, len(levels)))
    traces, palette = {}, {}
    for (target, _, i), colour in zip(levels, colours):
        name = f"{100 * float(raw['sparsity'][i]):.1f} %"
        traces[name] = {"v": raw["v"][i], "angle": raw["angle"][i]}
        palette[name] = matplotlib.colors.to_hex(colour)
    plot_v_traces(path, traces, palette, f"V along {args.episodes} episodes per sparsity ({args.controller}"
                                         f"{', ' + args.planner + ' planner' if controller_kind(args.controller).plans else ''})")


main = cli.command(build_parser, run)


if __name__ == "__main__":
    main()
