"""The CLI of what Experiments I and II share (COM-PACT, Sec. "Experiments"): flags, inputs, outputs.

The pipeline is ``compact_jax.search.experiment.run_experiment`` (search, select, verify, back off, save; its
docstring says what each flag changes). This module turns the flags into its ``Settings``, checks every input before
any work, loads the agent, its V, the planner and the latency model once (``prepare``) and writes the outputs once
(``write_outputs``): ``results.json``, ``search/`` (the resumable checkpoint and ``history.json``; until the run ends,
the verdict batches after the search), ``search_progress.png``, ``lyapunov_dense_vs_pruned.png``,
``boundary_curve.png`` and ``pruned_model/`` (``experiments.evaluate --checkpoint OUT/pruned_model`` runs it).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from compact_jax.io import atomic_write_json
from compact_jax.lyapunov.verdict import CRITERIA, VerdictConfig
from compact_jax.presets import from_preset, preset_names
from compact_jax.pruning import round_kept_units
from compact_jax.search.boundary import CONFIRMATION_SHARES
from compact_jax.search.cache import TraceCache
from compact_jax.search.cmaes import SearchConfig
from compact_jax.search.experiment import (VERDICT_CACHE, Experiment, Settings, check_verdict_cache, run_experiment,
                                           summary_lines)
from compact_jax.search.latency import load_latency_model
from compact_jax.search.planners import PLANNERS, agent_planner, planner_config
from compact_jax.search.problem import Problem, load_problem
from compact_jax.search.state import check_resumable
from compact_jax.tdmpc.config import MATMULS
from compact_jax.tdmpc.controller import CONTROLLERS, controller_kind
from experiments import cli
from experiments.plots import plot_boundary_curve, plot_search_progress, plot_v_traces


# Most episodes a sequential test may run, per search preset (``--max-verify-episodes``): what the machine affords.
VERIFY_EPISODES = {"cpu": 200, "gpu": 400, "cpu_plan": 200, "gpu_plan": 400, "tiny": 20}


def add_search_args(p: argparse.ArgumentParser) -> None:
    cli.add_out(p, "results.json, figures, search/, pruned_model/")
    cli.add_seed(p, help="seed of CMA-ES and of the episode starts")
    p.add_argument("--resume", action="store_true", help="continue the search checkpointed in OUT/search/")
    cli.add_checkpoint(p, "dense TD-MPC agent (default: the shipped agent)")
    cli.add_integrator(p, agent=True)
    p.add_argument("--lyapunov", default=None, help="its Lyapunov function (default: <checkpoint>/lyapunov)")
    p.add_argument("--controller", choices=CONTROLLERS, default="policy",
                   help="policy (default: the policy network alone, searches the encoder and pi groups) or plan "
                        "(the MPPI planner, searches every component group; GPU-sized)")
    p.add_argument("--planner", choices=PLANNERS, default="full",
                   help="with --controller plan: the planner of the search and the selection, the agent's (full) or "
                        "PlannerConfig.light() (light: the CPU fallback)")
    p.add_argument("--verify-planner", choices=PLANNERS, default="full",
                   help="with --controller plan: the planner that verifies the pick beside the dense agent "
                        "(default full)")
    p.add_argument("--matmul", choices=MATMULS, default="float32",
                   help="with --controller plan: the search planner's MLPs (bfloat16 / float16: operands and "
                        "hidden activations in 16 bits, float32 accumulation and outputs; the verification always "
                        "runs float32)")
    p.add_argument("--preset", choices=preset_names(SearchConfig), default="cpu",
                   help="search size: cpu (population 32, 12 generations, 3 episodes), gpu (256, 40, 5), cpu_plan "
                        "(8, 8, 2: --planner light on a CPU), gpu_plan (128, 20, 4) or tiny")
    p.add_argument("--time-budget", type=cli.positive_float, default=None,
                   help="seconds: stop the search (checkpointed) before a generation that would end later; continue "
                        "with --resume")
    cli.add_positive(p, "--blocks", None, "evaluate each population in this many blocks, one per device where there "
                                          "are that many (default 1; the same numbers on one device)")
    cli.add_positive(p, "--population", None, f"controllers per generation, in [4, {cli.POPULATION_MAX}] (overrides "
                                             "the preset)", minimum=4, maximum=cli.POPULATION_MAX)
    p.add_argument("--generations", type=int, default=None, help="CMA-ES generations (overrides preset)")
    p.add_argument("--episodes", type=int, default=None, help="episodes per controller in the search (overrides)")
    p.add_argument("--std-init", type=cli.number(float, above=0, maximum=cli.STD_INIT_MAX), default=None,
                   help=f"CMA-ES initial step size in sample units, in (0, {cli.STD_INIT_MAX:g}] (overrides the "
                        "preset)")
    p.add_argument("--criterion", choices=CRITERIA, default="both",
                   help="what the verdict's gate asks (compact_jax.lyapunov.verdict): both parts (default), the "
                        "physical part alone (the true state: converges, holds still, survives pushes in place, "
                        "returns, keeps the margin) or the Lyapunov part alone (COM-PACT's criterion on V); both "
                        "parts' boundaries are reported whatever the gate")
    p.add_argument("--risk", type=cli.number(float, above=0, maximum=0.9), default=0.05,
                   help="stated risk: a controller is stable when a sequential test (Wald's SPRT, alpha = 1 - "
                        "confidence = 0.05, beta 0.05) accepts that its gate's pass rate on fresh verdict episodes is "
                        ">= 1 - risk/2 rather than <= 1 - risk (default 0.05)")
    p.add_argument("--max-verify-episodes", type=cli.number(int, minimum=1, maximum=cli.VERIFY_EPISODES_MAX),
                   default=None,
                   help=f"most fresh verdict episodes a sequential test may run before it decides, at most "
                        f"{cli.VERIFY_EPISODES_MAX} (default: the "
                        "preset's, 200 on a CPU, 400 on a GPU; at least the clean episodes that accept at the smallest "
                        "confirmation share of the error rate: 167 at risk 0.05, 81 at risk 0.1)")
    p.add_argument("--margin-tolerance", type=cli.number(float, minimum=0, maximum=10), default=0.1,
                   help="the kept controller's disturbance margin may be this much below the dense loop's, rad/s "
                        "(default 0.1; part of the physical part)")
    cli.add_positive(p, "--curve-episodes", 20,
                     "fresh episodes per grid point of the boundary curve (default 20; rates with their intervals)",
                     maximum=10_000)
    p.add_argument("--verdict", choices=preset_names(VerdictConfig), default="default",
                   help="the verdict episodes' phases (compact_jax.lyapunov.verdict): default (task 125 + hold 200, "
                        "then pushes in place of +-0.2 rad/s and a +-1 rad/s kick, 75 steps each) or tiny (tests)")
    p.add_argument("--back-off-resolution", type=cli.fraction, default=0.01,
                   help="when the pick fails its verification, bisect toward the dense loop to this sparsity "
                        "resolution (fraction of TOLD, default 0.01)")
    p.add_argument("--max-coefficient", type=cli.number(float, above=0, maximum=1), default=0.95,
                   help="largest coefficient of a searched group (default 0.95; 1 would cut all but one unit)")
    cli.add_pruning_args(p)
    cli.add_positive(p, "--finetune-steps", 0,
                     "distil the dense agent into the selected controller for this many steps, verified before "
                     "and after (DAgger, experiments.finetune; default 0: no fine-tuning)", minimum=0)
    cli.add_positive(p, "--rounds", 1,
                     "iterative pruning: search, fine-tune the selected controller, search again on top of it, "
                     "this many times (needs --finetune-steps > 0; default 1)")
    cli.add_finetune_args(p, needs="--finetune-steps > 0")
    cli.add_positive(p, "--round-kept", 16,
                     "hardware-friendly widths: round the kept units of --round-groups up to a multiple of this "
                     "before selection, so selection, verification and the saved model use the rounded "
                     "controllers (default 16: XLA:CPU runs the encoder convolutions much faster at 16 or 32 "
                     "channels than at 17-31; rounding up only brings units back; 1: no rounding; at most "
                     f"{cli.ROUND_KEPT_MAX} and at most the units of the largest prunable group)",
                     maximum=cli.ROUND_KEPT_MAX)
    p.add_argument("--round-groups", nargs="+", default=None,
                   help="shell patterns of the group names --round-kept applies to (default: the encoder convs; "
                        "with --controller plan also every MLP the planner rolls out: dynamics, reward, pi, q1, q2)")
    p.add_argument("--latency-budget-ms", type=cli.positive_float, default=None,
                   help="only controllers whose predicted batch-1 latency is within this many ms are feasible; the "
                        "saved one is timed too (needs --latency-model)")
    p.add_argument("--latency-model", default=None,
                   help="latency_model.json of benchmarks.latency --profile-groups, measured on the target machine")
    cli.add_no_progress(p)


def search_config(args) -> SearchConfig:
    base = from_preset(SearchConfig, args.preset)
    overrides = {k: v for k, v in (("population", args.population), ("generations", args.generations),
                                   ("episodes", args.episodes), ("std_init", args.std_init), ("blocks", args.blocks))
                 if v is not None}
    return dataclasses.replace(base, **overrides)


def check_search_input(args) -> SearchConfig:
    """The search settings, after the checks that need no agent: flags, and with ``--resume`` a checkpoint to
    resume (so a missing one is refused before any work)."""
    config = search_config(args)
    if args.rounds > 1 and args.finetune_steps == 0:
        raise ValueError("--rounds > 1 prunes a fine-tuned controller further: give --finetune-steps > 0")
    cli.check_finetune_args(args)
    if args.finetune_steps > 0:
        cli.finetune_config(args, args.finetune_steps)
    if not controller_kind(args.controller).plans and (args.planner, args.verify_planner, args.matmul) != (
            "full", "full", "float32"):
        raise ValueError("--planner, --verify-planner and --matmul need --controller plan")
    if config.blocks > config.population:
        raise ValueError(f"--blocks {config.blocks} exceeds the population {config.population}")
    verdict_config(args)
    if args.resume:  # changed flags or a corrupt state, history or verdict batch are refused now, not after the
        # calibration (check_resumable: the checkpoint's arrays and history; check_verdict_cache: the batches)
        check_resumable(Path(args.out) / "search", {"seed": args.seed, "search": dataclasses.asdict(config),
                                                    "pruning": settings(args).pruning(0),
                                                    "verdict": verdict_config(args).to_dict()})
    check_verdict_cache(Path(args.out), args.resume)
    latency_model(args)
    return config


def round_groups(args) -> tuple[str, ...]:
    """``--round-groups``, or the controller's default (``ControllerKind.round_groups``)."""
    return tuple(args.round_groups or controller_kind(args.controller).round_groups)


def verdict_config(args) -> VerdictConfig:
    """The verdict of ``--verdict``, ``--criterion``, ``--risk``, ``--margin-tolerance`` and
    ``--max-verify-episodes`` (default: the search preset's); ``ValueError`` when the episodes cannot ever accept."""
    if not (0 < args.back_off_resolution < 1):
        raise ValueError(f"--back-off-resolution must be in (0, 1), got {args.back_off_resolution}")
    most = args.max_verify_episodes or VERIFY_EPISODES[args.preset]
    verdict = from_preset(VerdictConfig, args.verdict).replace(risk=args.risk, criterion=args.criterion,
                                                             margin_tolerance=args.margin_tolerance)
    try:
        verdict = verdict.replace(max_episodes=most)
        verdict.sequential()
        for share in CONFIRMATION_SHARES:  # every confirmation, at its share of the error rate, must be able to accept
            verdict.sequential(alpha=(1.0 - verdict.confidence) * share)
    except ValueError as e:
        raise ValueError(f"--max-verify-episodes {most} cannot show risk {args.risk} (the confirmations run at "
                         f"shares {list(CONFIRMATION_SHARES)} of the error rate): {e}") from None
    return verdict


def latency_model(args, problem: Problem | None = None):
    """The latency model of ``--latency-model`` for ``--controller`` when ``--latency-budget-ms`` is set, else None
    (``ValueError`` for a budget <= 0, a missing model, or one of other groups than ``problem``'s)."""
    if args.latency_budget_ms is None:
        if args.latency_model is not None:
            raise ValueError("--latency-model needs --latency-budget-ms")
        return None
    if args.latency_model is None:  # (the budget's flag type refuses one <= 0 or not finite)
        raise ValueError("--latency-budget-ms needs --latency-model (benchmarks.latency --profile-groups)")
    return load_latency_model(args.latency_model, args.controller, None if problem is None else problem.groups)


def settings(args) -> Settings:
    return Settings(seed=args.seed, controller=args.controller, planner=args.planner, verify_planner=args.verify_planner,
                    importance=args.importance, compensation=args.compensation, ridge=args.ridge,
                    calibration_episodes=args.calibration_episodes, curve_episodes=args.curve_episodes,
                    back_off_resolution=args.back_off_resolution, verdict=verdict_config(args),
                    round_kept=args.round_kept, round_groups=round_groups(args), rounds=args.rounds,
                    finetune=cli.finetune_config(args, args.finetune_steps) if args.finetune_steps > 0 else None,
                    latency_budget_ms=args.latency_budget_ms, resume=args.resume, time_budget=args.time_budget,
                    started=getattr(args, "started", None), progress=not args.no_progress)


@dataclasses.dataclass(frozen=True)
class Inputs:
    """Everything a run reads, checked and loaded once: the search's size, the problem (agent, V, planner, groups,
    calibration) and the latency model (or None)."""

    config: SearchConfig
    problem: Problem
    latency: object | None


def prepare(args, check=None) -> Inputs:
    """Check the flags (``check_search_input``), then load the problem after the checks that need its groups
    (``--round-groups``, the latency model's groups and ``check(layout)``, e.g. a start out of reach) and before
    the calibration."""
    config = check_search_input(args)
    cli.agent_env(args)  # refuses an --integrator other than the agent's
    kind = controller_kind(args.controller)
    planner = planner_config(args.planner, agent_planner(args.checkpoint), args.matmul) if kind.plans else None
    latency = []

    def checks(layout):
        if args.round_kept > 1:  # a pattern that matches no group is refused now, not after the search
            try:
                round_kept_units(layout.groups, np.zeros(len(layout.groups), np.float32), args.round_kept,
                                 round_groups(args))
            except ValueError as e:
                raise ValueError(f"--round-kept: {e}") from e
            units = max(g.n_units for g in layout.groups)
            if args.round_kept > units:
                raise ValueError(f"--round-kept {args.round_kept} exceeds the units of every prunable group (the "
                                 f"largest has {units}): give at most that, or 1 for no rounding")
        latency.append(latency_model(args, layout))
        if check is not None:
            check(layout)

    problem = load_problem(args.checkpoint, args.lyapunov, args.controller, args.importance, args.max_coefficient,
                           planner, criterion=args.criterion, compensation=args.compensation, ridge=args.ridge,
                           calibration_episodes=args.calibration_episodes, seed=args.seed, check=checks)
    return Inputs(config, problem, latency[0])


def run_search(args, objective, initial_c, name: str, inputs: Inputs | None = None) -> Experiment:
    """``run_experiment`` on the flags; ``initial_c(problem)``: CMA's start on the searched groups."""
    inputs = prepare(args, check=initial_c) if inputs is None else inputs
    say = None if args.no_progress else (lambda text: print(f"[{cli.elapsed(args)}] {text}", flush=True))
    return run_experiment(settings(args), inputs.config, inputs.problem, objective, initial_c(inputs.problem), name,
                          cli.out_dir(args), inputs.latency, say=say)


def write_outputs(experiment: Experiment, args) -> None:
    """``results.json`` (once) and the figures of a finished experiment; then the verdict batches go."""
    out, result, boundary = experiment.out, experiment.result, experiment.boundary
    atomic_write_json(out / "results.json", result)
    plot_search_progress(out / "search_progress.png", experiment.search, experiment.objective)
    traces = {}
    if boundary.kind != "dense" and boundary.verification.dense_v is not None:
        v = boundary.verification
        traces["dense"] = {"v": v.dense_v, "angle": v.dense_angle}
    if boundary.confirmation is not None:
        traces[f"pruned {100 * result['sparsity']:.1f} % (confirmation)"] = {
            "v": boundary.confirmation.v, "angle": boundary.confirmation.angle}
    if traces:
        plot_v_traces(out / "lyapunov_dense_vs_pruned.png", traces,
                      dict(zip(traces, ("tab:blue", "tab:orange"))),
                      f"V over task and hold, fresh verdict episodes ({args.controller})")
    plot_boundary_curve(out / "boundary_curve.png", result["boundary_curve"], result["verified_points"],
                        result["boundary"], result["risk"])
    cache = TraceCache(out / "search" / VERDICT_CACHE)
    cache.clear()
    if cache.root.is_dir() and not any(cache.root.iterdir()):
        cache.root.rmdir()


def finish(result: dict, *more_lines: str) -> dict:
    """Print the summary (and ``more_lines``); exit with status 1 when the search found no feasible controller, no
    pruned controller was confirmed, or the saved one misses the latency budget as measured."""
    for line in summary_lines(result):
        print(line)
    for line in more_lines:
        print(line)
    if not result["found"] or not result["stable"] or (result.get("latency") and
                                                        not result["latency"]["meets_budget"]):
        raise SystemExit(1)
    return result
