"""What Experiments I and II share (COM-PACT, Sec. "Experiments"): flags, the pipeline and its outputs.

The pipeline is a composition of the steps in ``compact_jax.search`` (``run_experiment``): load the dense agent
and its V (``problem.load_problem``), pick ``--episodes`` fixed starts on which V certifies the dense loop
(``problem.certified_starts``), run evosax CMA-ES over the coefficients of the searched groups (one evaluation of
the whole population per generation, ``cmaes.run_cmaes``), select among each generation's best feasible
controllers on ``--select-episodes`` fresh starts (``select.select_candidate``), verify the pick on
``--verify-episodes`` other fresh starts next to the dense one (``select.verify``), compact it physically and save
it (``compacted.save_pruned_agent``). The CLI writes the outputs once (``write_outputs``). ``stable`` in
``results.json`` means: stable (V decreasing monotonically to ≈ 0, no violation) in every verification episode in
which V certifies the dense controller (``verification.dense_certified_episodes``); ``stable_all_episodes`` asks
it of every episode.

Writes into ``--out``: ``results.json``, ``search/`` (the resumable checkpoint and ``history.json``),
``search_progress.png`` (convergence; every controller evaluated: sparsity against stable fraction),
``lyapunov_dense_vs_pruned.png`` (V along the verification episodes) and ``pruned_model/`` (the compacted agent: an
agent checkpoint with its pruning plan in the metadata, run in the dense agent's env — ``experiments.evaluate
--checkpoint OUT/pruned_model`` evaluates it, ``compact_jax.search.compacted.load_pruned_agent`` loads it with its
plan).

``--round-kept M`` (default 16; 1: off) rounds the candidates' kept units in ``--round-groups`` (default the
encoder convs) up to a multiple of M before selection (``compact_jax.pruning.round_kept_units``), so what is
selected, verified, reported and saved is the controller with hardware-friendly widths; ``stable_in_search`` /
``search_metrics`` still describe the unrounded one the search found (``round_kept.search_coefficients``).

``--latency-budget-ms X --latency-model OUT/latency_model.json`` (from ``benchmarks.latency --profile-groups`` on
the target machine) makes a controller feasible only when its predicted latency is within X ms
(``compact_jax.search.latency``), so the search returns the sparsest stable controller that also meets the
budget; the saved controller is then timed (``results.json["latency"]``) and the run exits with status 1 if the
measurement misses the budget.

The planner (``--controller plan``): ``--planner`` is the one the search and the selection evaluate with (``full``:
the agent's; ``light``: ``PlannerConfig.light()``, the CPU fallback), ``--verify-planner`` the one that verifies the
pick beside the dense agent (default ``full``); ``results.json`` names both (``searched_with``, ``verified_with``)
and the saved agent keeps its own planner. ``--time-budget S`` stops the search between generations before one that
would end more than S seconds after the command started (a chunk of a long GPU search; nothing but ``search/`` is
written, exit status 0) and the same command with ``--resume`` continues it; selection, verification and saving run
in the call that finishes the search. ``--blocks N`` evaluates each generation's population in N blocks, one per
device where there are N (``compact_jax.search.sharding``; the same numbers on one device with the same flag).
"""

from __future__ import annotations

import argparse
import dataclasses
import fnmatch
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from compact_jax.io import atomic_savefig, atomic_write_json
from compact_jax.presets import from_preset, preset_names
from compact_jax.pruning import (COMPENSATIONS, PruningPlan, coefficients_for_sparsity, module_widths,
                                 round_kept_units)
from compact_jax.pruning.compensation import DEFAULT_RIDGE, compensation_error
from compact_jax.pruning.importance import DATA_METHODS
from compact_jax.search.cmaes import SearchConfig, run_cmaes
from compact_jax.search.compacted import compacted_agent, save_pruned_agent
from compact_jax.search.evaluate import make_evaluator
from compact_jax.search.latency import latency_check, load_latency_model, with_predicted_latency
from compact_jax.search.objective import TARGET, Objective
from compact_jax.search.finetune import finetune_pruned
from compact_jax.search.planners import PLANNERS, agent_planner, planner_config, planner_entry, with_planner
from compact_jax.search.problem import Layout, Problem, certified_starts, load_problem, with_base
from compact_jax.lyapunov.verdict import VerdictConfig, episodes_for_risk
from compact_jax.search.boundary import CurvePoint, back_off, boundary_curve, with_margins
from compact_jax.search.select import (SELECTION_STREAM, Verification, search_candidates, search_result,
                                       select_candidate, verify)
from compact_jax.search.state import CHECKPOINT_DIR, SearchState, require_checkpoint
from compact_jax.tdmpc.config import MATMULS
from compact_jax.tdmpc.rollout import CONTROLLERS
from experiments import cli
from experiments.finetune import add_finetune_args, finetune_config
from experiments.plots import plot_v_traces

CANDIDATE_FACTOR = 4  # candidate starts per certified search episode
SEARCH_IMPORTANCE = ("l2", "l1") + DATA_METHODS  # taylor needs a loss the search does not have


def uniform_coefficients(problem: Problem | Layout, target: float, names: list[str] | None = None) -> np.ndarray:
    """Full coefficients: the smallest uniform coefficient of the groups ``names`` (default: the searched ones)
    reaching sparsity ``target``, the other groups 0 (ValueError if it can't)."""
    names = list(problem.space.names) if names is None else names
    c = coefficients_for_sparsity(target, problem.groups, which=names)
    if c.max() > problem.space.max_coefficient:
        raise ValueError(f"sparsity {100 * target:.1f} % needs a coefficient {c.max():.3f} on the groups {names}, "
                         f"above --max-coefficient {problem.space.max_coefficient}")
    return c


def matching_groups(problem: Problem | Layout, patterns: list[str] | None, flag: str) -> list[str]:
    """The searched groups whose names match any of the shell ``patterns`` (all of them for ``None``);
    ``ValueError`` naming ``flag`` if none does."""
    names = list(problem.space.names)
    if patterns is None:
        return names
    chosen = [n for n in names if any(fnmatch.fnmatchcase(n, p) for p in patterns)]
    if not chosen:
        raise ValueError(f"{flag} {' '.join(patterns)} match none of the searched groups {names}")
    return chosen


def add_pruning_args(p: argparse.ArgumentParser) -> None:
    """How a controller is pruned (every CLI that prunes the way the search does): ``--importance``,
    ``--compensation``, ``--ridge``, ``--calibration-episodes``."""
    p.add_argument("--importance", choices=SEARCH_IMPORTANCE, default="obs",
                   help="unit importance that orders pruning within a group: obs (default: the output error each "
                        "removal leaves after the least-squares refit, greedy OBS on calibration data), activation, "
                        "variance (data-driven) or l2, l1 (dense weights)")
    p.add_argument("--compensation", choices=COMPENSATIONS, default="lstsq",
                   help="what the layers reading a removed unit do: lstsq (default: refit their kept weights and "
                        "bias by ridge least squares on calibration data, per candidate), mean (fold the unit's mean "
                        "into the bias) or none (zero it)")
    p.add_argument("--ridge", type=cli.non_negative_float, default=DEFAULT_RIDGE,
                   help=f"ridge of the lstsq refit, relative to the mean input variance (default {DEFAULT_RIDGE})")
    cli.add_positive(p, "--calibration-episodes", 32,
                     "dense closed-loop episodes whose states calibrate compensation and importance (default 32)")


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
                   help="with --controller plan: the search planner's MLP matmuls (bfloat16: operands rounded, float32 "
                        "accumulation; the verification always runs float32)")
    p.add_argument("--preset", choices=preset_names(SearchConfig), default="cpu",
                   help="search size: cpu (population 32, 20 generations, 3 episodes), gpu (256, 40, 5), cpu_plan "
                        "(8, 8, 2: --planner light on a CPU), gpu_plan (128, 20, 4) or tiny")
    p.add_argument("--time-budget", type=cli.positive_float, default=None,
                   help="seconds: stop the search (checkpointed) before a generation that would end later; continue "
                        "with --resume")
    cli.add_positive(p, "--blocks", None, "evaluate each population in this many blocks, one per device where there "
                                          "are that many (default 1; the same numbers on one device)")
    p.add_argument("--population", type=int, default=None, help="controllers per generation (overrides preset)")
    p.add_argument("--generations", type=int, default=None, help="CMA-ES generations (overrides preset)")
    p.add_argument("--episodes", type=int, default=None, help="episodes per controller in the search (overrides)")
    p.add_argument("--std-init", type=cli.positive_float, default=None, help="CMA-ES initial step size in sample units")
    cli.add_positive(p, "--select-episodes", 30,
                     "fresh episodes on which each generation's best feasible controller is tested, dropped at its "
                     "first failure (default 30)")
    cli.add_positive(p, "--verify-episodes", 100,
                     "other fresh episodes on which the pick and the dense loop are compared with the full verdict "
                     "(default 100; at least the count --risk needs: 59 at 0.05)")
    p.add_argument("--risk", type=cli.fraction, default=0.05,
                   help="stated risk: stable means the 95 %% Clopper-Pearson lower bound of the certified rate (on the "
                        "starts where the dense loop is certified) is >= 1 - risk (default 0.05)")
    cli.add_positive(p, "--curve-episodes", 20,
                     "fresh episodes per grid point of the boundary curve (default 20; rates with their intervals)")
    p.add_argument("--verdict", choices=preset_names(VerdictConfig), default="default",
                   help="the verdict episodes' phases (compact_jax.lyapunov.verdict): default (task 125 + hold 100 + "
                        "a 1 rad/s kick and 75 steps to recover) or tiny (tests)")
    p.add_argument("--back-off-resolution", type=cli.fraction, default=0.01,
                   help="when the pick fails its verification, bisect toward the dense loop to this sparsity "
                        "resolution (fraction of TOLD, default 0.01)")
    p.add_argument("--max-coefficient", type=cli.number(float, above=0, maximum=1), default=0.95,
                   help="largest coefficient of a searched group (default 0.95; 1 would cut all but one unit)")
    add_pruning_args(p)
    cli.add_positive(p, "--finetune-steps", 0,
                     "distil the dense agent into the selected controller for this many steps, verified before "
                     "and after (DAgger, experiments.finetune; default 0: no fine-tuning)", minimum=0)
    cli.add_positive(p, "--rounds", 1,
                     "iterative pruning: search, fine-tune the selected controller, search again on top of it, "
                     "this many times (needs --finetune-steps > 0; default 1)")
    add_finetune_args(p)
    cli.add_positive(p, "--round-kept", 16,
                     "hardware-friendly widths: round the kept units of --round-groups up to a multiple of this "
                     "before selection, so selection, verification and the saved model use the rounded "
                     "controllers (default 16: XLA:CPU runs the encoder convolutions much faster at 16 or 32 "
                     "channels than at 17-31; rounding up only brings units back; 1: no rounding)")
    p.add_argument("--round-groups", nargs="+", default=["encoder/Conv_*"],
                   help="shell patterns of the group names --round-kept applies to (default: the encoder convs)")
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
    if not args.ridge >= 0:
        raise ValueError(f"--ridge must be >= 0, got {args.ridge}")
    if args.finetune_steps > 0:
        finetune_config(args, args.finetune_steps)
    if args.controller != "plan" and (args.planner, args.verify_planner, args.matmul) != ("full", "full", "float32"):
        raise ValueError("--planner, --verify-planner and --matmul need --controller plan")
    if config.blocks > config.population:
        raise ValueError(f"--blocks {config.blocks} exceeds the population {config.population}")
    if args.time_budget is not None and not args.time_budget > 0:
        raise ValueError(f"--time-budget must be > 0, got {args.time_budget}")
    verdict_config(args)
    if args.resume:
        require_checkpoint(Path(args.out) / "search")
    latency_model(args)
    return config


def verdict_config(args) -> VerdictConfig:
    """The verdict of ``--risk``; ``ValueError`` when ``--verify-episodes`` cannot reach it."""
    if not (0 < args.risk < 1):
        raise ValueError(f"--risk must be in (0, 1), got {args.risk}")
    if not (0 < args.back_off_resolution < 1):
        raise ValueError(f"--back-off-resolution must be in (0, 1), got {args.back_off_resolution}")
    verdict = from_preset(VerdictConfig, args.verdict).replace(risk=args.risk)
    need = episodes_for_risk(args.risk)
    if args.verify_episodes < need:
        raise ValueError(f"--verify-episodes {args.verify_episodes} cannot show risk {args.risk}: even with no "
                         f"failure that needs {need} episodes (or a larger --risk)")
    return verdict


def deployed(evaluate, round_to):
    """``evaluate`` of the deployable (rounded) coefficients of each row."""
    return lambda c: evaluate(np.stack([round_to(ci) for ci in np.asarray(c, np.float32)]))


def rounder(args, problem: Problem):
    """Coefficients -> the deployable ones (``--round-kept``), or None."""
    if args.round_kept <= 1:
        return None
    return lambda c: round_kept_units(problem.groups, c, args.round_kept, tuple(args.round_groups))


def latency_model(args, problem: Problem | None = None):
    """The latency model of ``--latency-model`` for ``--controller`` when ``--latency-budget-ms`` is set, else None
    (``ValueError`` for a budget <= 0, a missing model, or one of other groups than ``problem``'s)."""
    if args.latency_budget_ms is None:
        if args.latency_model is not None:
            raise ValueError("--latency-model needs --latency-budget-ms")
        return None
    if not args.latency_budget_ms > 0:
        raise ValueError(f"--latency-budget-ms must be > 0, got {args.latency_budget_ms}")
    if args.latency_model is None:
        raise ValueError("--latency-budget-ms needs --latency-model (benchmarks.latency --profile-groups)")
    return load_latency_model(args.latency_model, args.controller, None if problem is None else problem.groups)


def build_problem(args, check=None) -> Problem:
    """The dense agent, its V and the groups, after the checks that need the groups (``--round-groups``, the
    latency model's groups, and ``check(layout)``, e.g. a start out of reach) and before the calibration."""
    cli.agent_env(args)  # refuses an --integrator other than the agent's
    planner = planner_config(args.planner, agent_planner(args.checkpoint), args.matmul) if args.controller == "plan" \
        else None

    def checks(layout):
        if args.round_kept > 1:  # a pattern that matches no group is refused now, not after the search
            try:
                round_kept_units(layout.groups, np.zeros(len(layout.groups), np.float32), args.round_kept,
                                 tuple(args.round_groups))
            except ValueError as e:
                raise ValueError(f"--round-kept: {e}") from e
        latency_model(args, layout)
        if check is not None:
            check(layout)

    return load_problem(args.checkpoint, args.lyapunov, args.controller, args.importance, args.max_coefficient,
                        planner, compensation=args.compensation, ridge=args.ridge,
                        calibration_episodes=args.calibration_episodes, seed=args.seed, check=checks)


def _plot_progress(path: Path, search: SearchState, objective: Objective) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, ev = search.rows, search.evaluated
    gens = [r.generation for r in rows]
    fig, (ax_f, ax_s) = plt.subplots(1, 2, figsize=(12, 4.5))
    ax_f.plot(gens, [r.fitness_best for r in rows], "o-", ms=3, label="best fitness")
    ax_f.plot(gens, [r.fitness_mean for r in rows], "-", alpha=0.6, label="mean fitness")
    ax_f.set(xlabel="generation", ylabel="fitness (minimised)", title="CMA-ES convergence")
    ax_f.legend()
    s = 100 * np.asarray(ev.sparsity)
    sc = ax_s.scatter(s, ev.stable_fraction, c=ev.generation, s=8, cmap="viridis", alpha=0.7)
    fig.colorbar(sc, ax=ax_s, label="generation")
    if objective.kind == TARGET:
        ax_s.axvspan(100 * objective.target_low, 100 * objective.target_high, color="tab:orange", alpha=0.2,
                     label="target band")
    if search.best_feasible is not None:
        ax_s.axvline(100 * search.best_feasible.sparsity, color="tab:green", ls="--", label="best feasible")
    ax_s.set(xlabel="sparsity (%)", ylabel="stable fraction of the search episodes",
             title="every controller evaluated")
    ax_s.legend(loc="lower left")
    fig.tight_layout()
    atomic_savefig(fig, path)
    plt.close(fig)


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A finished coefficient search: its ``result`` (``results.json``) and what the figures need."""

    result: dict[str, Any]
    search: SearchState
    objective: Objective
    verification: Verification
    out: Path


def run_experiment(args, objective: Objective, initial_c, name: str, problem: Problem | None = None) -> Experiment:
    """Search, select, verify (fine-tune and verify again), for ``--rounds`` rounds, and save the pruned agent;
    nothing else is written (``write_outputs`` does that). ``initial_c(problem)``: CMA's start on the searched
    groups in the first round; a later round starts where the previous one ended, on its fine-tuned controller."""
    t_start = time.perf_counter()
    config = check_search_input(args)
    problem = build_problem(args, check=initial_c) if problem is None else problem
    c0 = initial_c(problem)
    latency = latency_model(args, problem)
    objective = objective.with_latency_budget(args.latency_budget_ms)
    out = cli.out_dir(args)
    keys, certification = certified_starts(problem, args.seed, 0, config.episodes, CANDIDATE_FACTOR * config.episodes)
    rounds = []
    for r in range(args.rounds):
        here = out if r == 0 else out / f"round_{r + 1}"
        step = search_round(args, problem, objective, config, keys, c0, here, r, latency,
                            started=getattr(args, "started", t_start))
        rounds.append(step)
        if r + 1 < args.rounds:
            c = step["selection"].coefficients
            problem = with_base(problem, step["finetuned"].expanded, c, args.importance, args.compensation,
                                args.ridge, args.calibration_episodes, args.seed)
            c0 = np.minimum(c[list(problem.space.searched)], problem.space.max_coefficient)
    last = rounds[-1]
    selection, before, tuned = last["selection"], last["verification"], last["finetuned"]
    after = last.get("after")
    final = before if after is None else after
    boundary = find_boundary(args, last["verifier"], selection, final, allow_back_off=tuned is None)
    c, final = boundary["coefficients"], boundary["verification"]
    model_dir, widths = save_model(out / "pruned_model", last["verifier"], c, tuned)
    round_kept = {"multiple": args.round_kept, "groups": list(args.round_groups)} if args.round_kept > 1 else None
    result = {
        "experiment": name,
        "seed": args.seed,
        "controller": args.controller,
        "checkpoint": cli.display_path(problem.checkpoint),
        "searched_with": planner_entry(problem, args.planner),
        "verified_with": planner_entry(last["verifier"], args.verify_planner),
        **search_result(problem, objective, config, last["search"], selection, final, certification, round_kept,
                        c=c, candidate=boundary["candidate"]),
        "risk": args.risk,
        "max_stable_sparsity": boundary["max_stable_sparsity"],
        "backed_off": boundary["backed_off"],
        "fallbacks": boundary["fallbacks"],
        "boundary_curve": boundary["curve"],
        "pruning": {**(problem.pruning_info or {}), "consumer_error": consumer_errors(problem, c)},
        "finetune": {"steps": args.finetune_steps, "before": before.to_dict(),
                     "after": None if after is None else after.to_dict(),
                     **({} if tuned is None else {"config": dataclasses.asdict(finetune_config(args, args.finetune_steps)),
                                                  "wall_s": tuned.log["wall_s"],
                                                  "steps_per_s": _rate(args.finetune_steps, tuned.log["wall_s"])})},
        "rounds": [round_summary(problem, rd) for rd in rounds],
        "module_widths": widths,
        "pruned_model": cli.display_path(model_dir),
        "latency": None if latency is None else latency_check(saved_cfg(problem), problem.params, problem.groups,
                                                              selection.coefficients, args.controller, latency,
                                                              args.latency_budget_ms),
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
    return Experiment(result, last["search"], objective, final, out)


def find_boundary(args, problem: Problem, selection, verified: Verification, allow_back_off: bool = True
                  ) -> dict[str, Any]:
    """The verified controller and the curve around it. ``verified``: the pick's verification (a fine-tuned pick is
    not backed off: ``allow_back_off`` False). If the pick failed: the other candidates that passed selection, best
    score first (up to 3, each on fresh starts), then the bisection toward the dense loop (``boundary.back_off``);
    the grid of the segment to the pick (``boundary.boundary_curve``) and every point's disturbance margin."""
    verdict, round_to = verdict_config(args), rounder(args, problem)
    c_pick = selection.coefficients
    chosen, backed_off, fallbacks, probes, candidate = None, False, [], [], selection.pick
    pick = CurvePoint(1.0, c_pick, selection.sparsity, verified, "pick")
    if not verified.stable and allow_back_off:
        order = [i for i in np.argsort(selection.score) if selection.ok[i] and i != selection.pick]  # best first
        for n, i in enumerate(order[:3]):
            c_i = selection.candidates.coefficients[i]
            v_i = verify(problem, c_i, args.seed, args.verify_episodes, verdict=verdict,
                         stream=SELECTION_STREAM + 100 + n)
            fallbacks.append({"sparsity": float(selection.candidates.sparsity[i]), "stable": v_i.stable,
                              "episodes": v_i.episodes, "certified_rate": v_i.pruned_stable_on_certified})
            if v_i.stable:
                chosen = CurvePoint(1.0, c_i, float(selection.candidates.sparsity[i]), v_i, "fallback")
                candidate = int(i)
                break
        if chosen is None:
            best, probes = back_off(problem, c_pick, args.seed, args.verify_episodes, verdict, round_to,
                                    args.back_off_resolution)
            chosen, candidate = best, None
        backed_off = True
    else:
        chosen = pick
    grid = boundary_curve(problem, c_pick, args.seed, args.curve_episodes, verdict, round_to)
    points = grid + [pick] + probes + ([chosen] if chosen is not None and
                                                                    chosen.kind == "fallback" else [])
    dense_margin, points = with_margins(problem, points, args.seed, verdict)
    if chosen is not None:
        chosen = next(p for p in points if p.kind == chosen.kind and p.alpha == chosen.alpha
                      and p.sparsity == chosen.sparsity)
    if chosen is None:  # nothing passed: the dense loop is the answer (its own verification, the pick's dense rows)
        zero = np.zeros_like(np.asarray(c_pick, np.float32))
        chosen = CurvePoint(0.0, zero, 0.0, pick.verification.of_dense(), "dense")
    dense_v = pick.verification.dense
    dense_row = {"alpha": 0.0, "sparsity": 0.0, "kind": "dense", "episodes": dense_v["episodes"],
                 "certified_rate": dense_v["certified"]["rate"], "certified_interval": dense_v["certified"]["interval"],
                 "settled_rate": dense_v["settled"]["rate"], "return_mean": dense_v["return_mean"],
                 "dense_return_mean": dense_v["return_mean"], "stable": True, "stopped_early": False,
                 "margin": dense_margin}
    curve = sorted([dense_row] + [p.to_dict() for p in points], key=lambda r: (r["alpha"], r["kind"]))
    verification = chosen.verification if chosen.verification.margin is not None else \
        chosen.verification.with_margin({"dense": dense_margin, "pruned": dense_margin})
    return {"coefficients": np.asarray(chosen.coefficients, np.float32), "verification": verification,
            "max_stable_sparsity": chosen.sparsity if verification.stable or chosen.kind == "dense" else None,
            "backed_off": backed_off, "fallbacks": fallbacks, "curve": curve, "kind": chosen.kind,
            "candidate": candidate if chosen.kind in ("pick", "fallback") else None}


def consumer_errors(problem: Problem, c) -> dict | None:
    """Per layer that reads a pruned unit, the relative output error the controller ``c`` leaves there, predicted
    from the calibration moments (``pruning.compensation.compensation_error``), with the search's compensation
    and with none: where pruning hurts, and how much the refit repairs."""
    if problem.calibration is None:
        return None
    out = {}
    for name, comp in ((problem.compensation.method if problem.compensation else "none", problem.compensation),
                       ("none", None)):
        errors = compensation_error(problem.groups, problem.base_params, c, problem.calibration, comp)
        out[name] = {k: round(v, 5) for k, v in errors.items()}
    return out


def _rate(steps: int, wall_s: float) -> float | None:
    return round(steps / wall_s, 3) if wall_s > 0 else None


def search_round(args, problem: Problem, objective: Objective, config: SearchConfig, keys, c0, here: Path,
                 index: int, latency=None, started: float | None = None) -> dict[str, Any]:
    """One round: search (resumed from ``here/search`` if asked and there), select, verify (with
    ``--verify-planner`` under ``plan``); with ``--finetune-steps``, fine-tune the pick (checkpointed in
    ``here/finetune``) and verify it again. Raises ``cli.Unfinished`` when ``--time-budget`` (from ``started``)
    stops the search."""
    evaluate = make_evaluator(problem.params, problem.v_variables, keys, problem.setup, problem.compensation,
                              problem.base)
    if latency is not None:
        evaluate = with_predicted_latency(evaluate, latency, problem.groups)
    round_to = rounder(args, problem)
    if round_to is not None:  # search over what is deployed: fitness, a target band and latency see rounded widths
        evaluate = deployed(evaluate, round_to)
    resume = args.resume and (here / "search" / CHECKPOINT_DIR).is_dir()
    # The controller and its planner settings belong to the search: a resumed search must judge as it began.
    settings = {"pruning": {"importance": args.importance, "compensation": args.compensation, "ridge": args.ridge,
                            "calibration_episodes": args.calibration_episodes, "round": index + 1,
                            "round_kept": [args.round_kept, list(args.round_groups)]},
                "searched_with": planner_entry(problem, args.planner)}
    search = run_cmaes(evaluate, problem.space, objective, config, args.seed, c0, checkpoint_dir=here / "search",
                       resume=resume, progress=not args.no_progress, extra_settings=settings,
                       time_budget=args.time_budget, started=started)
    if search.generations_done < config.generations:
        raise unfinished(args, search, config, here)
    verifier = verification_problem(args, problem)
    candidates = search_candidates(problem, search, args.round_kept if args.round_kept > 1 else None,
                                   tuple(args.round_groups))
    verdict = verdict_config(args)
    selection = select_candidate(problem, objective, candidates, args.seed, args.select_episodes, verdict)
    verification = verify(verifier, selection.coefficients, args.seed, args.verify_episodes, verdict=verdict)
    step = {"search": search, "selection": selection, "verification": verification, "finetuned": None,
            "verifier": verifier}
    if args.finetune_steps > 0:
        tuned = finetune_pruned(problem, selection.coefficients, finetune_config(args, args.finetune_steps),
                                args.seed, here / "finetune", resume=args.resume, progress=not args.no_progress,
                                settings=settings)
        step.update(finetuned=tuned, after=verify(verifier, selection.coefficients, args.seed, args.verify_episodes,
                                                  controller=tuned.expanded, verdict=verdict))
    return step


def round_summary(problem: Problem, step: dict) -> dict[str, Any]:
    """A round in ``results.json``: what it selected and its verification before / after fine-tuning."""
    before, after = step["verification"], step.get("after")

    def numbers(v):
        return None if v is None else {"stable": v.stable, "pruned_stable_on_certified": v.pruned_stable_on_certified,
                                       "return_mean": v.pruned["return_mean"],
                                       "dense_return_mean": v.dense["return_mean"]}

    return {"sparsity": step["selection"].sparsity, "found": step["selection"].found,
            "coefficients": {g.name: float(step["selection"].coefficients[i]) for i, g in enumerate(problem.groups)},
            "before": numbers(before), "after": numbers(after)}


def verification_problem(args, problem: Problem) -> Problem:
    """The problem that verifies the pick: ``problem`` with ``--verify-planner`` (float32) for the ``plan``
    controller, else ``problem`` itself. Its config (the agent's own planner with ``full``) is what is saved."""
    if args.controller != "plan":
        return problem
    return with_planner(problem, planner_config(args.verify_planner, agent_planner(problem.checkpoint)))


def unfinished(args, search: SearchState, config: SearchConfig, here: Path) -> cli.Unfinished:
    """The search in ``here`` stopped at ``--time-budget`` after ``search.generations_done`` generations."""
    done = search.generations_done
    message = (f"stopped at the time budget after {done} of {config.generations} generations (checkpointed in "
               f"{cli.display_path(here / 'search')}); continue with the same command and --resume")
    return cli.Unfinished(message, {"complete": False, "generations_done": done, "generations": config.generations,
                                    "generation_wall_s": [r.wall_s for r in search.rows]})


def saved_cfg(problem: Problem):
    """The config the saved agent plans with: whatever planner searched or verified, the dense agent's own."""
    return dataclasses.replace(problem.cfg, planner=agent_planner(problem.checkpoint))


def save_model(path: Path, problem: Problem, c, tuned=None) -> tuple[Path, dict[str, int]]:
    """Save the controller pruned with ``c`` — compensated and compacted, or ``tuned`` (``search.finetune.Finetuned``)
    — as a pruned agent (with its plan and the dense agent's own planner, in the dense agent's env); returns its
    folder and its module widths."""
    if tuned is None:
        small_cfg, small = compacted_agent(problem.cfg, problem.compensated(c), problem.groups, c)
    else:
        small_cfg, small = tuned.cfg, tuned.params
    small_cfg = dataclasses.replace(small_cfg, planner=saved_cfg(problem).planner)
    widths = module_widths(problem.groups.leaf_paths, [np.shape(x) for x in jax.tree_util.tree_leaves(small)])
    model_dir = save_pruned_agent(path, small_cfg, small, PruningPlan(problem.groups, tuple(float(x) for x in c)),
                                  integrator=problem.setup.env.config.integrator,
                                  source=cli.display_path(problem.checkpoint))
    return model_dir, widths


def write_outputs(experiment: Experiment, args) -> None:
    """``results.json`` (once) and the figures of a finished experiment."""
    out, result, verification = experiment.out, experiment.result, experiment.verification
    atomic_write_json(out / "results.json", result)
    _plot_progress(out / "search_progress.png", experiment.search, experiment.objective)
    pruned = f"pruned {100 * result['sparsity']:.1f} %"
    plot_v_traces(out / "lyapunov_dense_vs_pruned.png",
                  {"dense": {"v": verification.v[0], "angle": verification.angle[0]},
                   pruned: {"v": verification.v[1], "angle": verification.angle[1]}},
                  {"dense": "tab:blue", pruned: "tab:orange"},
                  f"V on {verification.episodes} verification episodes ({args.controller})")
    plot_boundary_curve(out / "boundary_curve.png", result["boundary_curve"], result["max_stable_sparsity"],
                        result["risk"])


def plot_boundary_curve(path: Path, curve: list[dict], chosen: float | None, risk: float) -> None:
    """The segment from the dense loop to the pick (COM-PACT's Table 3 along the found direction): certified rate
    with its 95 % interval, settled rate and return against sparsity; the margin on a second panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted(curve, key=lambda r: r["sparsity"])
    x = np.asarray([100 * r["sparsity"] for r in rows])
    rate = np.asarray([np.nan if r["certified_rate"] is None else r["certified_rate"] for r in rows])
    lo = np.asarray([r["certified_interval"][0] for r in rows])
    hi = np.asarray([r["certified_interval"][1] for r in rows])
    fig, (ax, ax_m) = plt.subplots(1, 2, figsize=(11, 4))
    ax.errorbar(x, rate, yerr=[np.nan_to_num(rate - lo), np.nan_to_num(hi - rate)], fmt="o-", capsize=3,
                label="certified (95 % CI)")
    ax.plot(x, [r["settled_rate"] for r in rows], "s--", label="settled (angle)")
    ax.axhline(1 - risk, color="k", ls=":", lw=0.8, label=f"1 - risk = {1 - risk:g}")
    if chosen is not None:
        ax.axvline(100 * chosen, color="tab:green", ls=":", label="max stable sparsity")
    ax.set(xlabel="sparsity (% of TOLD)", ylabel="rate", ylim=(-0.05, 1.05), title="along the found direction")
    ax.legend(fontsize=7)
    ax_r = ax.twinx()
    ax_r.plot(x, [r["return_mean"] for r in rows], "^:", color="tab:gray")
    ax_r.set(ylabel="return (grey)")
    ax_m.plot(x, [np.nan if r["margin"] is None else r["margin"]["kick"] for r in rows], "o-")
    ax_m.set(xlabel="sparsity (% of TOLD)", ylabel="largest kick recovered from (rad/s)", title="disturbance margin")
    fig.tight_layout()
    atomic_savefig(fig, path)
    plt.close(fig)


def finish(result: dict, *more_lines: str) -> dict:
    """Print the summary (and ``more_lines``); exit with status 1 when the search found no feasible controller, or
    the saved one misses the latency budget as measured."""
    print_summary(result)
    for line in more_lines:
        print(line)
    if not result["found"] or (result.get("latency") and not result["latency"]["meets_budget"]):
        raise SystemExit(1)
    return result


def print_summary(result: dict) -> None:
    v = result["verification"]
    margin = v.get("margin") or {}
    print(f"{'controller':<10} {'sparsity':>9} {'ctrl sparsity':>13} {'certified':>10} {'settled':>8} {'return':>7} "
          f"{'margin':>7}")
    for label, m, s, cs, mg in (("dense", v["dense"], 0.0, 0.0, margin.get("dense")),
                                ("pruned", v["pruned"], result["sparsity"], result["controller_sparsity"],
                                 margin.get("pruned"))):
        kick = "-" if mg is None else f"{mg['kick']:g}"
        print(f"{label:<10} {100 * s:>8.2f}% {100 * cs:>12.2f}% {m['stable_fraction']:>10.2f} "
              f"{m['settled_fraction']:>8.2f} {m['return_mean']:>7.1f} {kick:>7}")
    print(f"verdict ({v['episodes']} fresh verification episodes, risk {result['risk']}): {result['verdict']}")
    if result.get("backed_off"):
        print(f"the search's pick ({100 * result['selection']['picked_sparsity']:.2f} %) failed its verification: "
              f"{len(result['fallbacks'])} other candidate(s) tried, then backed off along the segment to the dense "
              f"loop -> {100 * result['sparsity']:.2f} %")
    print("boundary curve (alpha: sparsity, certified [95 % interval], settled, return, margin rad/s):")
    for r in result["boundary_curve"]:
        lo, hi = r["certified_interval"]
        mg = "-" if r["margin"] is None else f"{r['margin']['kick']:g}"
        rate = "-" if r["certified_rate"] is None else f"{r['certified_rate']:.2f}"
        print(f"  {r['alpha']:>5.3f} {r['kind']:<8} {100 * r['sparsity']:>6.2f} %  {rate} [{lo:.2f}, {hi:.2f}] "
              f"settled {r['settled_rate']:.2f}  return {r['return_mean']:.1f}  margin {mg}"
              f"  ({r['episodes']} ep{', stopped early' if r['stopped_early'] else ''})")
    mss = result["max_stable_sparsity"]
    print(f"max stable sparsity: {'none' if mss is None else f'{100 * mss:.2f} % of TOLD'}")
    if result.get("round_kept"):
        r = result["round_kept"]
        print(f"kept units of {', '.join(r['groups'])} rounded up to multiples of {r['multiple']}: sparsity "
              f"{100 * r['search_sparsity']:.2f} % as searched -> {100 * result['sparsity']:.2f} % as saved")
    if result.get("latency"):
        lat = result["latency"]
        print(f"latency budget {lat['budget_ms']:g} ms: predicted {lat['predicted_ms']:.3f} ms, measured p50 "
              f"{lat['measured_p50_ms']:.3f} ms (dense {lat['dense_measured_p50_ms']:.3f} ms) -> "
              f"{'meets it' if lat['meets_budget'] else 'MISSES it'}; this machine runs the dense controller at "
              f"{lat['speed_vs_profile']:.2f} x the profiled latency, at the profiled speed it "
              f"{'meets' if lat['meets_budget_at_profile_speed'] else 'misses'} it")
    nonzero = {k: round(c, 3) for k, c in result["coefficients"].items() if c > 0}
    print("coefficients:", nonzero or "none")
    print("found (feasible in the search and stable on the selection episodes):", "yes" if result["found"] else "NO")

