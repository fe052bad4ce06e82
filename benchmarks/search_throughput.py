"""Throughput of the coefficient search: whole CMA-ES generations on the shipped agent and its V.

    python -m benchmarks.search_throughput --out benchmarks/results [--controller policy|plan] [--planner full|light]
        [--population 8 32 64] [--episodes 3] [--generations 3] [--blocks 1 2] [--matmul float32 bfloat16 float16]
        [--verdict-check 3]

Each generation is what ``experiments.stability_boundary --compensation none`` runs (the searches' default per-candidate
lstsq refit adds its own cost, timed by ``benchmarks.compensation_speed``): evosax CMA-ES ``ask``, the population's
masked params (``compact_jax.pruning.masked_params``), ``P × K`` closed-loop episodes of 125 steps (MJX physics + 28×28
ray-cast frame + controller + dense reference encoder + V), the Lyapunov metrics and ``tell``; timed from the
search's own per-generation wall clock. The first generation includes compilation and is reported apart. Per row:
controller-episodes per minute and the achieved FLOP/s against the device's peak (``benchmarks.timing.peak_flops``),
the FLOPs counted analytically (XLA's ``cost_analysis`` counts a loop body once): per agent step the controller
(``planner.plan_flops`` or encoder + pi) plus the reference encoder and V — matrix products only, the physics and the
ray-cast frame not counted. ``--blocks`` (``compact_jax.search.sharding``): one block per device where there are
that many; ``scaling`` compares each row with ``blocks = 1`` at the same population.

``--matmul bfloat16`` (or ``float16``) times the planner's MLPs in 16 bits (``PlannerConfig.matmul``). It is kept only
where it judges as float32 does: ``--verdict-check K`` runs a fixed set of controllers (dense, and uniform pruning of
the planner-only groups — dynamics, reward, Q — at 5, 10 and 20 % of TOLD) on K fresh episodes with every
``--matmul`` and beside the control ``float32_highest`` (float32 with every product at full precision), and keeps a
reduced precision only where its V verdicts are no further from the control's than float32's are
(``keeps_verdicts``; use >= 64 episodes): on a GPU float32's products are TF32, whose rounding alone flips some
near-boundary verdicts. ``v_verdicts_differ`` counts the episodes that differ from float32,
``v_verdicts_differ_from_control`` from the control; the angle flags (settled at the last step) are reported
apart: on an already-unstable controller they are chaos, not precision.
Writes ``search_throughput_<platform>[_<controller>].json``.
"""

from __future__ import annotations

import math
import os

import jax
import numpy as np

from benchmarks.timing import machine_info, peak_flops
from compact_jax.io import atomic_write_json
from compact_jax.pruning import coefficients_for_sparsity
from compact_jax.search.cmaes import SearchConfig, run_cmaes
from compact_jax.search.evaluate import make_evaluator
from compact_jax.search.objective import Objective
from compact_jax.search.planners import PLANNERS, agent_planner, planner_config, planner_entry, with_planner
from compact_jax.search.problem import Problem, load_problem
from compact_jax.streams import episode_keys
from compact_jax.search.select import judge
from compact_jax.tdmpc.config import MATMULS
from compact_jax.tdmpc.model import forward_flops
from compact_jax.tdmpc.planner import plan_flops
from compact_jax.tdmpc.controller import CONTROLLERS, controller_kind
from experiments import cli

STEPS = 125  # agent steps per episode
VERDICT_GROUPS = ("dynamics/", "reward/", "q1/", "q2/")  # the groups only the planner reads
VERDICT_SPARSITIES = (0.05, 0.10, 0.20)
CONTROL = "float32_highest"  # the verdict check's control: float32 with every product at full precision


def build_parser():
    p = cli.parser("python -m benchmarks.search_throughput", __doc__)
    cli.add_positive(p, "--population", [8, 32, 64], f"population sizes P to time (in [4, {cli.POPULATION_MAX}], "
                                                     "CMA-ES)", nargs="+", minimum=4, maximum=cli.POPULATION_MAX)
    cli.add_positive(p, "--episodes", 3, "episodes K per controller (default 3, the cpu preset)")
    cli.add_positive(p, "--generations", 3, "generations per P (the first one compiles, so >= 2)", minimum=2)
    cli.add_positive(p, "--blocks", [1], "population blocks to time, one per device where there are that many "
                                         "(default 1)", nargs="+")
    p.add_argument("--controller", choices=CONTROLLERS, default="policy", help="the controller searched")
    p.add_argument("--planner", choices=PLANNERS, default="full",
                   help="with --controller plan: the agent's planner (full, default) or PlannerConfig.light()")
    p.add_argument("--matmul", choices=MATMULS, nargs="+", default=["float32"],
                   help="with --controller plan: the planner MLPs' matmul precisions to time (default float32)")
    cli.add_positive(p, "--verdict-check", 0, "with --controller plan and a --matmul besides float32: episodes of "
                                              "the fixed controllers whose verdicts each precision must keep "
                                              "(default 0: no check)", minimum=0)
    cli.add_checkpoint(p)
    cli.add_integrator(p, agent=True)
    cli.add_seed(p)
    cli.add_out(p, "search_throughput_<platform>[_plan].json (benchmarks/results holds the committed ones)")
    return p


def episode_flops(problem: Problem) -> int:
    """Analytic FLOPs of one closed-loop episode of ``problem``'s controller, scored by V (matrix products)."""
    f = forward_flops(problem.cfg.model)
    controller = plan_flops(problem.cfg) if controller_kind(problem.setup.controller).plans else \
        sum(f[c] for c in controller_kind(problem.setup.controller).components)
    v = 2 * sum(math.prod(x.shape) for path, x in jax.tree_util.tree_leaves_with_path(problem.v_variables)
                if "kernel" in jax.tree_util.keystr(path))
    return STEPS * (controller + f["encoder"] + v)


def time_generations(problem: Problem, args, population: int, blocks: int) -> dict:
    keys = episode_keys(args.seed, "search", args.episodes)
    evaluate = make_evaluator(problem.params, problem.v_variables, keys, problem.setup)
    config = SearchConfig(population=population, generations=args.generations, episodes=args.episodes,
                          blocks=blocks)
    search = run_cmaes(evaluate, problem.space, Objective.max_sparsity(), config, args.seed,
                       np.full(problem.space.dim, 0.02), progress=False)
    walls = [r.wall_s for r in search.rows]
    gen_s = float(np.median(walls[1:]))
    episodes = population * args.episodes
    flops = episode_flops(problem) * episodes / gen_s
    return {"population": population, "episodes": args.episodes, "blocks": blocks,
            "devices_used": math.gcd(blocks, len(jax.devices())), "first_generation_s": walls[0],
            "generation_s_median": round(gen_s, 3), "controller_episodes_per_min": round(60 * episodes / gen_s, 1),
            "controller_steps_per_s": round(STEPS * episodes / gen_s, 1), "achieved_flops": flops}


def verdict_check(problems: dict[str, Problem], episodes: int, seed: int) -> dict:
    """The fixed controllers on ``episodes`` fresh starts under each precision; do the verdicts match float32's?"""
    base = problems["float32"]
    names = [g.name for g in base.groups if g.name.startswith(VERDICT_GROUPS) and g.kind == "component"]
    cs = [coefficients_for_sparsity(s, base.groups, which=names) for s in VERDICT_SPARSITIES]
    keys = episode_keys(seed, "evaluation", episodes)
    runs = {m: judge(p, cs, keys).raw for m, p in problems.items()}
    # The control: float32 itself under another rounding (every product at full float32 precision instead of the
    # backend's default, TF32 on a GPU's tensor cores). The verdicts it flips are the floor of what rounding alone
    # does to near-boundary episodes, against which a reduced precision's flips can be read. On a CPU the two are
    # the same arithmetic.
    with jax.default_matmul_precision("highest"):
        control = judge(base, cs, keys).raw
    judged = {**runs, CONTROL: control}
    verdicts = {m: {k: np.asarray(raw["per_episode"][k]).astype(bool).tolist() for k in ("stable", "angle_settled")}
                for m, raw in judged.items()}
    returns = {m: np.asarray(raw["aggregate"]["return_mean"]).round(1).tolist() for m, raw in judged.items()}
    # The decision is V's verdict (what the search judges by); the angle flags are reported apart: on controllers
    # that are already unstable, where the pole happens to be at the last step is chaos, not precision.
    stable = {m: v["stable"] for m, v in verdicts.items()}
    angle_flags = {m: int(np.sum(np.asarray(verdicts[m]["angle_settled"])
                                 != np.asarray(verdicts["float32"]["angle_settled"]))) for m in verdicts}
    return {"episodes": episodes, "seed_stream": "evaluation", "groups": names,
            "controllers": ["dense"] + [f"uniform {100 * s:g} %" for s in VERDICT_SPARSITIES],
            "verdicts": verdicts, "return_mean": returns,
            "agrees_with_float32": {m: stable[m] == stable["float32"] for m in problems},
            "v_verdicts_differ": differing(stable, "float32"), "control": CONTROL,
            "v_verdicts_differ_from_control": differing(stable, CONTROL), "angle_flags_differ": angle_flags,
            "keeps_verdicts": keeps_verdicts(stable)}


def differing(stable: dict[str, list], reference: str) -> dict[str, int]:
    """Per precision, the episodes whose V verdict differs from ``reference``'s."""
    return {m: int(np.sum(np.asarray(v) != np.asarray(stable[reference]))) for m, v in stable.items()}


def keeps_verdicts(stable: dict[str, list]) -> bool:
    """Whether every reduced precision in ``stable`` (precision -> per-episode V verdicts, with ``"float32"`` and
    the control) judges as well as the search's own float32: no further from the control's verdicts — every product
    at full float32 precision, the most exact arithmetic here — than float32 is. On a GPU float32 is TF32, whose
    rounding alone flips near-boundary episodes, so "identical to float32" would hold a 16-bit mode to a standard
    float32 itself misses; on a CPU the control *is* float32 and the rule asks for identical verdicts."""
    floor = differing(stable, CONTROL)
    return all(n <= floor["float32"] for m, n in floor.items() if m not in ("float32", CONTROL))


def run(args):
    if not controller_kind(args.controller).plans and (args.planner != "full" or args.matmul != ["float32"] or args.verdict_check):
        raise ValueError("--planner, --matmul and --verdict-check apply to --controller plan")
    if max(args.blocks) > min(args.population):  # a block holds ceil(P / blocks) >= 1 controllers (in_blocks)
        raise ValueError(f"--blocks {max(args.blocks)} exceeds the population {min(args.population)}: each block "
                         "needs at least one controller")
    cli.agent_env(args)  # refuses an --integrator other than the agent's
    problem = load_problem(args.checkpoint, controller=args.controller)
    problems = {"float32": problem}
    if controller_kind(args.controller).plans:
        agent = agent_planner(args.checkpoint)
        problems = {m: with_planner(problem, planner_config(args.planner, agent, m)) for m in args.matmul}
    out = cli.out_dir(args)
    peaks, rows = peak_flops(), []
    for matmul, pb in problems.items():
        for n in args.population:
            for blocks in args.blocks:
                row = {"matmul": matmul, **time_generations(pb, args, n, blocks)}
                # XLA runs float32 products as TF32 on the tensor cores where there are any (a GPU's default
                # precision: 88 TFLOP/s measured on an H200, above its 67 TFLOP/s fp32 peak); float16 products run
                # at bfloat16's rate.
                peak = peaks.get("bf16") if matmul != "float32" else peaks.get("tf32", peaks.get("fp32"))
                row["fraction_of_peak"] = None if peak is None else row["achieved_flops"] / peak
                one = next((r for r in rows if r["matmul"] == matmul and r["population"] == n and r["blocks"] == 1),
                           None)
                row["scaling"] = None if one is None else row["controller_episodes_per_min"] / (
                    one["controller_episodes_per_min"] * row["devices_used"])
                rows.append(row)
    check = None
    if args.verdict_check:
        if "float32" not in problems:
            problems = {"float32": with_planner(problem, planner_config(args.planner, agent_planner(args.checkpoint))),
                        **problems}
        check = verdict_check(problems, args.verdict_check, args.seed)
    device = jax.devices()[0]
    result = {"benchmark": "search_throughput", **machine_info(), "devices": len(jax.devices()),
              "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None,
              "controller": args.controller, "evaluated_with": planner_entry(next(iter(problems.values())),
                                                                             args.planner),
              "searched_groups": list(problem.space.names), "episode_flops": episode_flops(problem),
              "flops_note": "per agent step: the controller (plan_flops / encoder + pi) + reference encoder + V, "
                            "matrix products only; physics and rendering not counted",
              "peak_flops": peaks, "rows": rows, "verdict_check": check}
    suffix = "" if args.controller == CONTROLLERS[0] else f"_{args.controller}"
    path = atomic_write_json(out / f"search_throughput_{device.platform}{suffix}.json", result)
    print(f"{'matmul':>8} {'P':>4} {'K':>3} {'blocks':>6} {'1st gen (s)':>11} {'gen (s)':>8} {'ctrl-ep/min':>11} "
          f"{'GFLOP/s':>9} {'of peak':>8}")
    for r in rows:
        frac = "-" if r["fraction_of_peak"] is None else f"{100 * r['fraction_of_peak']:.1f}%"
        print(f"{r['matmul']:>8} {r['population']:>4} {r['episodes']:>3} {r['blocks']:>6} "
              f"{r['first_generation_s']:>11.1f} {r['generation_s_median']:>8.2f} "
              f"{r['controller_episodes_per_min']:>11,.1f} {r['achieved_flops'] / 1e9:>9,.1f} {frac:>8}")
    if check is not None:
        print(f"verdict check ({check['episodes']} episodes of {', '.join(check['controllers'])}): "
              + ", ".join(f"{m} V verdicts {'agree' if a else 'DIFFER'} (angle flags differ on "
                          f"{check['angle_flags_differ'][m]})" for m, a in check["agrees_with_float32"].items())
              + f"; V verdicts that differ from {CONTROL}'s (every product at full float32 precision): "
              + ", ".join(f"{m} {n}" for m, n in check["v_verdicts_differ_from_control"].items() if m != CONTROL)
              + f" of {check['episodes'] * len(check['controllers'])} -> "
              + f"{'keep' if check['keeps_verdicts'] else 'do not use'} the reduced precision")
    print(f"wrote {path}")
    return result


main = cli.command(build_parser, run)


if __name__ == "__main__":
    main()
