"""What Experiments I and II run (COM-PACT, Sec. "Experiments"): search, select, verify, back off, save.

``run_experiment`` composes the steps of this package: pick fixed starts on which V certifies the dense loop
(``problem.certified_starts``), run evosax CMA-ES over the coefficients of the searched groups (``cmaes.run_cmaes``;
stopped at a time budget it raises ``compact_jax.io.Unfinished``, checkpointed), select among each generation's
best feasible controllers on fresh starts, dropping one at its first failure (``select.select_candidate``), verify
the pick beside the dense loop on other fresh starts with the full verdict (``select.verify``), and — when the
pick fails — try the other survivors, then bisect toward the dense loop (``find_boundary``, ``boundary.back_off``);
the boundary curve and the disturbance margins around the answer; then compact and save it
(``compacted.save_pruned_agent``). Every verdict batch after the search is kept in ``OUT/search/verdicts``
(``search.cache``), so a run killed there and resumed goes on where it stopped. ``experiments.coefficient_search``
is the CLI around it.

``Settings`` holds what the flags decide; ``Round`` is one round's typed record; the experiment's
``results.json`` is assembled once (``experiment_result``).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from compact_jax.io import Unfinished, display_path
from compact_jax.lyapunov.verdict import VerdictConfig
from compact_jax.pruning import PruningPlan, module_widths, round_kept_units
from compact_jax.pruning.compensation import DEFAULT_RIDGE, compensation_error
from compact_jax.search.boundary import CurvePoint, back_off, boundary_curve, with_margins
from compact_jax.search.cache import TraceCache
from compact_jax.search.cmaes import SearchConfig, run_cmaes
from compact_jax.search.compacted import compacted_agent, save_pruned_agent
from compact_jax.search.evaluate import make_evaluator
from compact_jax.search.finetune import FinetuneConfig, Finetuned, finetune_pruned
from compact_jax.search.latency import latency_check, with_predicted_latency
from compact_jax.search.objective import Objective
from compact_jax.search.planners import agent_planner, planner_config, planner_entry, with_planner
from compact_jax.search.problem import Problem, certified_starts, with_base
from compact_jax.search.select import (SELECTION_STREAM, Selection, Verification, search_candidates, search_result,
                                       select_candidate, verify)
from compact_jax.search.state import CHECKPOINT_DIR, SearchState
from compact_jax.tdmpc.controller import controller_kind

CANDIDATE_FACTOR = 4  # candidate starts per certified search episode
VERDICT_CACHE = "verdicts"  # OUT/search/verdicts: the verdict batches after the search, until results.json is written
FALLBACKS = 3  # other survivors of the selection tried before the bisection


@dataclasses.dataclass(frozen=True)
class Settings:
    """What the flags of a coefficient search decide beyond the search's size (``SearchConfig``)."""

    seed: int = 0
    controller: str = "policy"
    planner: str = "full"
    verify_planner: str = "full"
    importance: str = "obs"
    compensation: str = "lstsq"
    ridge: float = DEFAULT_RIDGE
    calibration_episodes: int = 32
    select_episodes: int = 30
    verify_episodes: int = 100
    curve_episodes: int = 20
    back_off_resolution: float = 0.01
    verdict: VerdictConfig = VerdictConfig()
    round_kept: int = 16
    round_groups: tuple[str, ...] | None = None  # None: the controller's (ControllerKind.round_groups)
    rounds: int = 1
    finetune: FinetuneConfig | None = None
    latency_budget_ms: float | None = None
    resume: bool = False
    time_budget: float | None = None
    started: float | None = None
    progress: bool = True

    def __post_init__(self):
        if self.round_groups is None:
            object.__setattr__(self, "round_groups", tuple(controller_kind(self.controller).round_groups))

    @property
    def finetune_steps(self) -> int:
        return 0 if self.finetune is None else self.finetune.steps

    def pruning(self, index: int) -> dict[str, Any]:
        """How round ``index`` prunes: part of the search's settings (a resumed search must prune as it began)."""
        return {"importance": self.importance, "compensation": self.compensation, "ridge": self.ridge,
                "calibration_episodes": self.calibration_episodes, "round": index + 1,
                "round_kept": [self.round_kept, list(self.round_groups)]}


@dataclasses.dataclass(frozen=True)
class Round:
    """One round: the search, its selection, the pick's verification (``verifier``: the problem that verified it),
    and, with fine-tuning, the fine-tuned controller and its verification (``after``)."""

    search: SearchState
    selection: Selection
    verification: Verification
    verifier: Problem
    finetuned: Finetuned | None = None
    after: Verification | None = None

    def summary(self, problem: Problem) -> dict[str, Any]:
        """The round in ``results.json``: what it selected and its verification before / after fine-tuning."""

        def numbers(v):
            return None if v is None else {"stable": v.stable, "pruned_stable_on_certified":
                                           v.pruned_stable_on_certified, "return_mean": v.pruned["return_mean"],
                                           "dense_return_mean": v.dense["return_mean"]}

        return {"sparsity": self.selection.sparsity, "found": self.selection.found,
                "coefficients": {g.name: float(self.selection.coefficients[i]) for i, g in enumerate(problem.groups)},
                "before": numbers(self.verification), "after": numbers(self.after)}


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A finished coefficient search: its ``result`` (``results.json``) and what the figures need."""

    result: dict[str, Any]
    search: SearchState
    objective: Objective
    verification: Verification
    out: Path


def rounder(settings: Settings, problem: Problem):
    """Coefficients -> the deployable ones (``round_kept``), or None."""
    if settings.round_kept <= 1:
        return None
    return lambda c: round_kept_units(problem.groups, c, settings.round_kept, tuple(settings.round_groups))


def deployed(evaluate, round_to):
    """``evaluate`` of the deployable (rounded) coefficients of each row."""
    return lambda c: evaluate(np.stack([round_to(ci) for ci in np.asarray(c, np.float32)]))


def verification_problem(settings: Settings, problem: Problem) -> Problem:
    """The problem that verifies the pick: ``problem`` with the verification planner (float32) for a controller
    that plans, else ``problem`` itself. Its config (the agent's own planner with ``full``) is what is saved."""
    if not controller_kind(settings.controller).plans:
        return problem
    return with_planner(problem, planner_config(settings.verify_planner, agent_planner(problem.checkpoint)))


def saved_cfg(problem: Problem):
    """The config the saved agent plans with: whatever planner searched or verified, the dense agent's own."""
    return dataclasses.replace(problem.cfg, planner=agent_planner(problem.checkpoint))


def save_model(path: Path, problem: Problem, c, tuned: Finetuned | None = None) -> tuple[Path, dict[str, int]]:
    """Save the controller pruned with ``c`` — compensated and compacted, or ``tuned`` — as a pruned agent (with
    its plan and the dense agent's own planner, in the dense agent's env); returns its folder and module widths."""
    if tuned is None:
        small_cfg, small = compacted_agent(problem.cfg, problem.compensated(c), problem.groups, c)
    else:
        small_cfg, small = tuned.cfg, tuned.params
    small_cfg = dataclasses.replace(small_cfg, planner=saved_cfg(problem).planner)
    widths = module_widths(problem.groups.leaf_paths, [np.shape(x) for x in jax.tree_util.tree_leaves(small)])
    model_dir = save_pruned_agent(path, small_cfg, small, PruningPlan(problem.groups, tuple(float(x) for x in c)),
                                  integrator=problem.setup.env.config.integrator,
                                  source=display_path(problem.checkpoint))
    return model_dir, widths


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


def search_round(s: Settings, problem: Problem, objective: Objective, config: SearchConfig, keys, c0, here: Path,
                 index: int, latency=None) -> Round:
    """One round: search (resumed from ``here/search`` if asked and there), select, verify (with the verification
    planner under a planning controller); with fine-tuning, fine-tune the pick (checkpointed in ``here/finetune``)
    and verify it again. Raises ``Unfinished`` when the time budget (from ``s.started``) stops the search."""
    evaluate = make_evaluator(problem.params, problem.v_variables, keys, problem.setup, problem.compensation,
                              problem.base)
    if latency is not None:
        evaluate = with_predicted_latency(evaluate, latency, problem.groups)
    round_to = rounder(s, problem)
    if round_to is not None:  # search over what is deployed: fitness, a target band and latency see rounded widths
        evaluate = deployed(evaluate, round_to)
    resume = s.resume and (here / "search" / CHECKPOINT_DIR).is_dir()
    # The controller and its planner settings belong to the search: a resumed search must judge as it began.
    settings = {"pruning": s.pruning(index), "searched_with": planner_entry(problem, s.planner)}
    search = run_cmaes(evaluate, problem.space, objective, config, s.seed, c0, checkpoint_dir=here / "search",
                       resume=resume, progress=s.progress, extra_settings=settings, time_budget=s.time_budget,
                       started=s.started)
    if search.generations_done < config.generations:
        done = search.generations_done
        raise Unfinished(f"stopped at the time budget after {done} of {config.generations} generations "
                         f"(checkpointed in {display_path(here / 'search')}); continue with the same command and "
                         "--resume", {"complete": False, "generations_done": done, "generations": config.generations,
                                      "generation_wall_s": [r.wall_s for r in search.rows]})
    verifier = verification_problem(s, problem)
    candidates = search_candidates(problem, search, s.round_kept if s.round_kept > 1 else None, tuple(s.round_groups))
    selection = select_candidate(problem, objective, candidates, s.seed, s.select_episodes, s.verdict)
    verification = verify(verifier, selection.coefficients, s.seed, s.verify_episodes, verdict=s.verdict)
    if s.finetune is None:
        return Round(search, selection, verification, verifier)
    tuned = finetune_pruned(problem, selection.coefficients, s.finetune, s.seed, here / "finetune", resume=s.resume,
                            progress=s.progress, settings=settings)
    after = verify(verifier, selection.coefficients, s.seed, s.verify_episodes, controller=tuned.expanded,
                   verdict=s.verdict)
    return Round(search, selection, verification, verifier, tuned, after)


def find_boundary(s: Settings, problem: Problem, selection: Selection, verified: Verification,
                  allow_back_off: bool = True) -> dict[str, Any]:
    """The verified controller and the curve around it. ``verified``: the pick's verification (a fine-tuned pick is
    not backed off: ``allow_back_off`` False). If the pick failed: the other candidates that passed selection, best
    score first (up to ``FALLBACKS``, each on fresh starts), then the bisection toward the dense loop
    (``boundary.back_off``); the grid of the segment to the pick (``boundary.boundary_curve``) and every point's
    disturbance margin."""
    verdict, round_to = s.verdict, rounder(s, problem)
    c_pick = selection.coefficients
    chosen, backed_off, fallbacks, probes, candidate = None, False, [], [], selection.pick
    pick = CurvePoint(1.0, c_pick, selection.sparsity, verified, "pick")
    if not verified.stable and allow_back_off:
        order = [i for i in np.argsort(selection.score) if selection.ok[i] and i != selection.pick]  # best first
        for n, i in enumerate(order[:FALLBACKS]):
            c_i = selection.candidates.coefficients[i]
            v_i = verify(problem, c_i, s.seed, s.verify_episodes, verdict=verdict, stream=SELECTION_STREAM + 100 + n)
            fallbacks.append({"sparsity": float(selection.candidates.sparsity[i]), "stable": v_i.stable,
                              "episodes": v_i.episodes, "certified_rate": v_i.pruned_stable_on_certified})
            if v_i.stable:
                chosen = CurvePoint(1.0, c_i, float(selection.candidates.sparsity[i]), v_i, "fallback")
                candidate = int(i)
                break
        if chosen is None:
            chosen, probes = back_off(problem, c_pick, s.seed, s.verify_episodes, verdict, round_to,
                                      s.back_off_resolution)
            candidate = None
        backed_off = True
    else:
        chosen = pick
    grid = boundary_curve(problem, c_pick, s.seed, s.curve_episodes, verdict, round_to)
    points = grid + [pick] + probes + ([chosen] if chosen is not None and chosen.kind == "fallback" else [])
    dense_margin, points = with_margins(problem, points, s.seed, verdict)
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


def run_experiment(s: Settings, config: SearchConfig, problem: Problem, objective: Objective, c0, name: str,
                   out: Path, latency=None) -> Experiment:
    """Search, select, verify (fine-tune and verify again), for ``s.rounds`` rounds, back off if the pick fails,
    and save the pruned agent into ``out/pruned_model``; nothing else is written. ``c0``: CMA's start on the
    searched groups in the first round; a later round starts where the previous one ended, on its fine-tuned
    controller. ``latency``: the latency model of a budget (``s.latency_budget_ms``), or None."""
    t_start = time.perf_counter()
    objective = objective.with_latency_budget(s.latency_budget_ms)
    cache = TraceCache(out / "search" / VERDICT_CACHE)
    if not s.resume:
        cache.clear()  # a fresh run reads nothing of an older one
    problem = dataclasses.replace(problem, trace_cache=cache)
    keys, certification = certified_starts(problem, s.seed, 0, config.episodes, CANDIDATE_FACTOR * config.episodes)
    rounds: list[Round] = []
    for r in range(s.rounds):
        rounds.append(search_round(s, problem, objective, config, keys, c0, out if r == 0 else out / f"round_{r + 1}",
                                   r, latency))
        if r + 1 < s.rounds:
            c = rounds[-1].selection.coefficients
            problem = with_base(problem, rounds[-1].finetuned.expanded, c, s.importance, s.compensation, s.ridge,
                                s.calibration_episodes, s.seed)
            c0 = np.minimum(c[list(problem.space.searched)], problem.space.max_coefficient)
    last = rounds[-1]
    final = last.verification if last.after is None else last.after
    boundary = find_boundary(s, last.verifier, last.selection, final, allow_back_off=last.finetuned is None)
    c, final = boundary["coefficients"], boundary["verification"]
    model_dir, widths = save_model(out / "pruned_model", last.verifier, c, last.finetuned)
    result = experiment_result(s, config, problem, objective, name, rounds, boundary, certification, model_dir, widths,
                               latency)
    result["wall_s"] = round(time.perf_counter() - t_start, 1)
    if cache.hits:
        print(f"resumed: {cache.hits} finished verdict batches read back from {display_path(cache.root)}, "
              f"{cache.misses} run")
    return Experiment(result, last.search, objective, final, out)


def experiment_result(s: Settings, config: SearchConfig, problem: Problem, objective: Objective, name: str,
                      rounds: list[Round], boundary: dict, certification, model_dir: Path, widths: dict, latency
                      ) -> dict[str, Any]:
    """``results.json`` of a finished experiment (``search_result``'s numbers plus the verdict's and the run's)."""
    last = rounds[-1]
    c, final, tuned = boundary["coefficients"], boundary["verification"], last.finetuned
    round_kept = {"multiple": s.round_kept, "groups": list(s.round_groups)} if s.round_kept > 1 else None
    wall = None if tuned is None else tuned.log["wall_s"]
    return {
        "experiment": name,
        "seed": s.seed,
        "controller": s.controller,
        "checkpoint": display_path(problem.checkpoint),
        "searched_with": planner_entry(problem, s.planner),
        "verified_with": planner_entry(last.verifier, s.verify_planner),
        **search_result(problem, objective, config, last.search, last.selection, final, certification, round_kept,
                        c=c, candidate=boundary["candidate"]),
        "risk": s.verdict.risk,
        "max_stable_sparsity": boundary["max_stable_sparsity"],
        "backed_off": boundary["backed_off"],
        "fallbacks": boundary["fallbacks"],
        "boundary_curve": boundary["curve"],
        "pruning": {**(problem.pruning_info or {}), "consumer_error": consumer_errors(problem, c)},
        "finetune": {"steps": s.finetune_steps, "before": last.verification.to_dict(),
                     "after": None if last.after is None else last.after.to_dict(),
                     **({} if tuned is None else {"config": dataclasses.asdict(s.finetune), "wall_s": wall,
                                                  "steps_per_s": round(s.finetune_steps / wall, 3) if wall else None})},
        "rounds": [rd.summary(problem) for rd in rounds],
        "module_widths": widths,
        "pruned_model": display_path(model_dir),
        "latency": None if latency is None else latency_check(saved_cfg(problem), problem.params, problem.groups,
                                                              last.selection.coefficients, s.controller, latency,
                                                              s.latency_budget_ms),
    }


def summary_lines(result: dict) -> list[str]:
    """The short table a finished experiment prints: dense vs pruned, the verdict, the boundary curve."""
    lines = []

    def out(*parts) -> None:
        lines.append(" ".join(str(p) for p in parts))

    v = result["verification"]
    margin = v.get("margin") or {}
    out(f"{'controller':<10} {'sparsity':>9} {'ctrl sparsity':>13} {'certified':>10} {'settled':>8} {'return':>7} "
          f"{'margin':>7}")
    for label, m, s, cs, mg in (("dense", v["dense"], 0.0, 0.0, margin.get("dense")),
                                ("pruned", v["pruned"], result["sparsity"], result["controller_sparsity"],
                                 margin.get("pruned"))):
        kick = "-" if mg is None else f"{mg['kick']:g}"
        out(f"{label:<10} {100 * s:>8.2f}% {100 * cs:>12.2f}% {m['stable_fraction']:>10.2f} "
              f"{m['settled_fraction']:>8.2f} {m['return_mean']:>7.1f} {kick:>7}")
    out(f"verdict ({v['episodes']} fresh verification episodes, risk {result['risk']}): {result['verdict']}")
    if result.get("backed_off"):
        out(f"the search's pick ({100 * result['selection']['picked_sparsity']:.2f} %) failed its verification: "
              f"{len(result['fallbacks'])} other candidate(s) tried, then backed off along the segment to the dense "
              f"loop -> {100 * result['sparsity']:.2f} %")
    out("boundary curve (alpha: sparsity, certified [95 % interval], settled, return, margin rad/s):")
    for r in result["boundary_curve"]:
        lo, hi = r["certified_interval"]
        mg = "-" if r["margin"] is None else f"{r['margin']['kick']:g}"
        rate = "-" if r["certified_rate"] is None else f"{r['certified_rate']:.2f}"
        out(f"  {r['alpha']:>5.3f} {r['kind']:<8} {100 * r['sparsity']:>6.2f} %  {rate} [{lo:.2f}, {hi:.2f}] "
              f"settled {r['settled_rate']:.2f}  return {r['return_mean']:.1f}  margin {mg}"
              f"  ({r['episodes']} ep{', stopped early' if r['stopped_early'] else ''})")
    mss = result["max_stable_sparsity"]
    out(f"max stable sparsity: {'none' if mss is None else f'{100 * mss:.2f} % of TOLD'}")
    if result.get("round_kept"):
        r = result["round_kept"]
        rounded = (result.get("selection") or {}).get("picked_sparsity", result["sparsity"])  # before any back-off
        out(f"kept units of {', '.join(r['groups'])} rounded up to multiples of {r['multiple']}: the pick's sparsity "
              f"{100 * r['search_sparsity']:.2f} % as searched -> {100 * rounded:.2f} % rounded")
    if result.get("latency"):
        lat = result["latency"]
        out(f"latency budget {lat['budget_ms']:g} ms: predicted {lat['predicted_ms']:.3f} ms, measured p50 "
              f"{lat['measured_p50_ms']:.3f} ms (dense {lat['dense_measured_p50_ms']:.3f} ms) -> "
              f"{'meets it' if lat['meets_budget'] else 'MISSES it'}; this machine runs the dense controller at "
              f"{lat['speed_vs_profile']:.2f} x the profiled latency, at the profiled speed it "
              f"{'meets' if lat['meets_budget_at_profile_speed'] else 'misses'} it")
    nonzero = {k: round(c, 3) for k, c in result["coefficients"].items() if c > 0}
    out("coefficients:", nonzero or "none")
    out("found (feasible in the search and stable on the selection episodes):", "yes" if result["found"] else "NO")
    return lines
