"""What Experiments I and II run (COM-PACT, Sec. "Experiments"): search, verify, back off, confirm, save.

``run_experiment`` composes the steps of this package: pick fixed starts on which the dense loop passes the search's
short check (``problem.certified_starts``), run evosax CMA-ES over the coefficients of the searched groups
(``cmaes.run_cmaes``; stopped at a time budget it raises ``compact_jax.io.Unfinished``, checkpointed), offer each
generation's best feasible controller best score first (``select.search_candidates``), then verify them in turn with
the full verdict and a sequential test, back off toward the dense loop when none passes, confirm what is kept on
fresh starts and measure both parts' boundaries, the margins and the curve (``boundary.find_boundary``); then
compact and save it (``compacted.save_pruned_agent``). Every verdict batch after the search is kept in
``OUT/search/verdicts`` (``search.cache``), so a run killed there and resumed goes on where it stopped.
``experiments.coefficient_search`` is the CLI around it.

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
from compact_jax.lyapunov.closed_loop import TRACE_FIELDS
from compact_jax.lyapunov.verdict import VerdictConfig
from compact_jax.pruning import PruningPlan, module_widths, round_kept_units
from compact_jax.pruning.compensation import DEFAULT_RIDGE, compensation_error
from compact_jax.search.boundary import Boundary, find_boundary
from compact_jax.search.cache import TraceCache
from compact_jax.search.cmaes import SearchConfig, run_cmaes
from compact_jax.search.compacted import compacted_agent, save_pruned_agent
from compact_jax.search.evaluate import make_evaluator
from compact_jax.search.finetune import FinetuneConfig, Finetuned, finetune_pruned
from compact_jax.search.latency import latency_check, with_predicted_latency
from compact_jax.search.objective import Objective
from compact_jax.search.planners import agent_planner, planner_config, planner_entry, with_planner
from compact_jax.search.problem import Problem, certified_starts, with_base
from compact_jax.search.select import Candidates, search_candidates, search_result
from compact_jax.search.state import CHECKPOINT_DIR, SearchState
from compact_jax.tdmpc.controller import controller_kind

CANDIDATE_FACTOR = 4  # candidate starts per certified search episode
VERDICT_CACHE = "verdicts"  # OUT/search/verdicts: the verdict batches after the search, until results.json is written


def trace_problem(arrays: dict[str, np.ndarray]) -> str | None:
    """What is wrong with one stored batch of verdict traces (``select.verdict_batch``: ``VerdictTrace`` fields with
    leading axes ``(P, K)``), or None: the trunk's ``v``, ``angle``, ``velocity`` ``(P, K, Lt+1)`` and ``reward``,
    ``invalid`` ``(P, K, Lt)``; the branches' the same with a branch axis before the steps; floats and, for
    ``invalid``, bools. (Not their finiteness: a controller with non-finite parameters has non-finite traces.)"""
    shape = {k: tuple(np.shape(arrays[k])) for k in TRACE_FIELDS}
    trunk, branch = shape["v"], shape["branch_v"]
    if len(trunk) != 3 or trunk[-1] < 2 or len(branch) != 4 or branch[:2] != trunk[:2] or branch[-1] < 2:
        return f"v {list(trunk)} and branch_v {list(branch)} are not shaped (P, K, steps + 1) and (P, K, B, steps + 1)"
    want = {"angle": trunk, "velocity": trunk, "reward": trunk[:-1] + (trunk[-1] - 1,),
            "invalid": trunk[:-1] + (trunk[-1] - 1,), "branch_angle": branch, "branch_velocity": branch,
            "branch_reward": branch[:-1] + (branch[-1] - 1,), "branch_invalid": branch[:-1] + (branch[-1] - 1,)}
    wrong = [f"{k} {list(shape[k])} (not {list(w)})" for k, w in want.items() if shape[k] != w]
    if wrong:
        return "mis-shaped " + ", ".join(wrong)
    dtypes = [k for k in TRACE_FIELDS
              if not (arrays[k].dtype == np.bool_ if k.endswith("invalid") else np.issubdtype(arrays[k].dtype,
                                                                                              np.floating))]
    if dtypes:
        return f"{dtypes} have the wrong dtype ({[str(arrays[k].dtype) for k in dtypes]})"
    return None


def check_verdict_cache(out: Path, resume: bool) -> None:
    """Before any work: ``out/search/verdicts`` is a folder if it is there and, with ``resume`` (whose run reads it
    back), every batch in it holds well-formed verdict traces (``TraceCache.check``, ``trace_problem``);
    ``ValueError`` naming the file otherwise. (A fresh run clears the batches.)"""
    cache = TraceCache(Path(out) / "search" / VERDICT_CACHE)
    if not resume:
        if cache.root.exists() and not cache.root.is_dir():
            raise ValueError(f"the verdict cache {str(cache.root)!r} is not a folder; remove it or use another --out")
        return
    try:
        cache.check(TRACE_FIELDS, trace_problem)
    except ValueError as e:
        raise ValueError(f"--resume: {e}; remove it (its batches are run again) or start again with another --out"
                         ) from None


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
    """One round: the search, the candidates it offers (best first), the problem that verifies them
    (``verifier``: with the verification planner) and, with fine-tuning, the fine-tuned first candidate."""

    search: SearchState
    candidates: Candidates
    verifier: Problem
    finetuned: Finetuned | None = None

    def summary(self, problem: Problem) -> dict[str, Any]:
        """The round in ``results.json``: its best candidate."""
        c = self.candidates.coefficients[0]
        return {"sparsity": float(self.candidates.sparsity[0]), "found": self.candidates.any_feasible,
                "coefficients": {g.name: float(c[i]) for i, g in enumerate(problem.groups)},
                "finetuned": self.finetuned is not None}


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A finished coefficient search: its ``result`` (``results.json``) and what the figures need."""

    result: dict[str, Any]
    search: SearchState
    objective: Objective
    boundary: Boundary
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
    """One round: search (resumed from ``here/search`` if asked and there) and the candidates it offers; with
    fine-tuning, the first candidate fine-tuned (checkpointed in ``here/finetune``). Raises ``Unfinished`` when the
    time budget (from ``s.started``) stops the search."""
    evaluate = make_evaluator(problem.params, problem.v_variables, keys, problem.setup, problem.compensation,
                              problem.base)
    if latency is not None:
        evaluate = with_predicted_latency(evaluate, latency, problem.groups)
    round_to = rounder(s, problem)
    if round_to is not None:  # search over what is deployed: fitness, a target band and latency see rounded widths
        evaluate = deployed(evaluate, round_to)
    resume = s.resume and (here / "search" / CHECKPOINT_DIR).is_dir()
    # The controller and its planner settings belong to the search: a resumed search must judge as it began.
    settings = {"pruning": s.pruning(index), "searched_with": planner_entry(problem, s.planner),
                "verdict": s.verdict.to_dict()}
    search = run_cmaes(evaluate, problem.space, objective, config, s.seed, c0, checkpoint_dir=here / "search",
                       resume=resume, progress=s.progress, extra_settings=settings, time_budget=s.time_budget,
                       started=s.started)
    if search.generations_done < config.generations:
        done = search.generations_done
        raise Unfinished(f"stopped at the time budget after {done} of {config.generations} generations "
                         f"(checkpointed in {display_path(here / 'search')}); continue with the same command and "
                         "--resume", {"complete": False, "generations_done": done, "generations": config.generations,
                                      "generation_wall_s": [r.wall_s for r in search.rows]})
    candidates = search_candidates(problem, objective, search, s.round_kept if s.round_kept > 1 else None,
                                   tuple(s.round_groups))
    verifier = verification_problem(s, problem)
    if s.finetune is None:
        return Round(search, candidates, verifier)
    tuned = finetune_pruned(problem, candidates.coefficients[0], s.finetune, s.seed, here / "finetune",
                            resume=s.resume, progress=s.progress, settings=settings)
    return Round(search, candidates, verifier, tuned)


def run_experiment(s: Settings, config: SearchConfig, problem: Problem, objective: Objective, c0, name: str,
                   out: Path, latency=None, say=None) -> Experiment:
    """Search (fine-tune), for ``s.rounds`` rounds, then verify, back off, confirm (``boundary.find_boundary``) and
    save the pruned agent into ``out/pruned_model``; nothing else is written. ``c0``: CMA's start on the searched
    groups in the first round; a later round starts where the previous one ended, on its fine-tuned controller.
    ``latency``: the latency model of a budget (``s.latency_budget_ms``), or None. ``say(text)``: names each phase
    after the search (progress)."""
    t_start = time.perf_counter()
    objective = objective.with_latency_budget(s.latency_budget_ms)
    cache = TraceCache(out / "search" / VERDICT_CACHE)
    if not s.resume:
        cache.clear()  # a fresh run reads nothing of an older one
    problem = dataclasses.replace(problem, trace_cache=cache)
    keys, certification = certified_starts(problem, s.seed, "search", config.episodes, CANDIDATE_FACTOR * config.episodes)
    rounds: list[Round] = []
    for r in range(s.rounds):
        rounds.append(search_round(s, problem, objective, config, keys, c0, out if r == 0 else out / f"round_{r + 1}",
                                   r, latency))
        if r + 1 < s.rounds:
            c = rounds[-1].candidates.coefficients[0]
            problem = with_base(problem, rounds[-1].finetuned.expanded, c, s.importance, s.compensation, s.ridge,
                                s.calibration_episodes, s.seed)
            c0 = np.minimum(c[list(problem.space.searched)], problem.space.max_coefficient)
    last = rounds[-1]
    verifier = dataclasses.replace(last.verifier, trace_cache=cache)
    boundary = find_boundary(verifier, last.candidates, s.seed, s.verdict, curve_episodes=s.curve_episodes,
                             resolution=s.back_off_resolution, rounder=rounder(s, problem),
                             tuned=None if last.finetuned is None else last.finetuned.expanded, progress=say)
    tuned = last.finetuned if boundary.kind == "pick" else None
    model_dir, widths = save_model(out / "pruned_model", verifier, boundary.coefficients, tuned)
    result = experiment_result(s, config, problem, objective, name, rounds, boundary, certification, model_dir, widths,
                               latency)
    result["wall_s"] = round(time.perf_counter() - t_start, 1)
    if cache.hits:
        print(f"resumed: {cache.hits} finished verdict batches read back from {display_path(cache.root)}, "
              f"{cache.misses} run")
    return Experiment(result, last.search, objective, boundary, out)


def experiment_result(s: Settings, config: SearchConfig, problem: Problem, objective: Objective, name: str,
                      rounds: list[Round], boundary: Boundary, certification, model_dir: Path, widths: dict, latency
                      ) -> dict[str, Any]:
    """``results.json`` of a finished experiment (``search_result``'s numbers plus the verdict's and the run's)."""
    last = rounds[-1]
    c, conf = boundary.coefficients, boundary.confirmation
    round_kept = {"multiple": s.round_kept, "groups": list(s.round_groups)} if s.round_kept > 1 else None
    tuned = last.finetuned
    wall = None if tuned is None else tuned.log["wall_s"]
    verification = boundary.verification if boundary.kind != "dense" else boundary.points[0].verification
    stable = boundary.confirmed
    return {
        "experiment": name,
        "seed": s.seed,
        "controller": s.controller,
        "criterion": s.verdict.criterion,
        "checkpoint": display_path(problem.checkpoint),
        "searched_with": planner_entry(problem, s.planner),
        "verified_with": planner_entry(last.verifier, s.verify_planner),
        **search_result(problem, objective, config, last.search, last.candidates, c, boundary.candidate),
        "round_kept": round_kept,
        "risk": s.verdict.risk,
        "stable": stable,
        "stated_confidence": boundary.stated_confidence if stable else None,
        "verdict": (conf.verdict_line(boundary.stated_confidence) if conf is not None else
                    "no pruned controller passed: the dense loop is the answer"),
        "max_stable_sparsity": boundary.sparsity,
        "boundary": {"gate": boundary.sparsity, "physical": boundary.boundaries["physical"],
                     "lyapunov": boundary.boundaries["lyapunov"], "gate_verified": boundary.boundaries["gate"]},
        "verification": None if verification is None else verification.to_dict(),
        "confirmation": None if conf is None else conf.to_dict(),
        "confirmations": boundary.confirmations,
        "margin": {"dense": boundary.dense_margin, "pruned": None if conf is None else conf.margin["pruned"],
                   "tolerance": s.verdict.margin_tolerance, "kept": None if conf is None else conf.margin["kept"]},
        "tests_made": boundary.tests_made,
        "backed_off": boundary.kind not in ("pick",),
        "kept": boundary.kind,
        "verified_points": [p.to_dict() for p in boundary.points],
        "non_monotone": boundary.non_monotone,
        "boundary_curve": boundary.curve,
        "return_mean": None if conf is None else conf.pruned["return_mean"],
        # the dense loop on the kept controller's confirmation starts (its first ones), else its verification's
        "dense_return_mean": next((r.dense["return_mean"] for r in (conf, verification)
                                   if r is not None and r.dense is not None), None),
        "certified_starts": certification,
        "pruning": {**(problem.pruning_info or {}), "consumer_error": consumer_errors(problem, c)},
        "finetune": {"steps": s.finetune_steps,
                     **({} if tuned is None else {"config": dataclasses.asdict(s.finetune), "wall_s": wall,
                                                  "steps_per_s": round(s.finetune_steps / wall, 3) if wall else None})},
        "rounds": [rd.summary(problem) for rd in rounds],
        "module_widths": widths,
        "pruned_model": display_path(model_dir),
        "latency": None if latency is None else latency_check(saved_cfg(problem), problem.params, problem.groups,
                                                              c, s.controller, latency, s.latency_budget_ms),
    }


def _rate(r: dict | None) -> str:
    if r is None or r.get("rate") is None:
        return "-"
    lo, hi = r["interval"]
    return f"{r['k']}/{r['n']} [{lo:.2f}, {hi:.2f}]"


def summary_lines(result: dict) -> list[str]:
    """The short table a finished experiment prints: dense vs pruned per part, the verdict, the boundaries, the
    curve."""
    lines = []
    out = lines.append
    v, conf = result["verification"], result["confirmation"]
    out(f"{'controller':<10} {'sparsity':>9} {'stream':<15} {'physical':>22} {'lyapunov':>22} {'return':>7} "
        f"{'margin':>7}")
    margin = result["margin"]
    beside = next((r for r in (conf, v) if r is not None and r["dense"] is not None), None)
    if beside is not None:  # the dense loop on the first starts of the confirmation (else the verification)
        d = beside["dense"]
        out(f"{'dense':<10} {0.0:>8.2f}% {beside['stream']:<15} {_rate(d['physical']):>22} "
            f"{_rate(d['lyapunov']):>22} {d['return_mean']:>7.1f} {margin['dense']['kick']:>7g}")
    for label, row in (("verified", v), ("confirmed", conf)):
        if row is None or (label == "verified" and conf is not None and row["stream"] == conf["stream"]):
            continue
        mg = "-" if row.get("margin") is None else f"{row['margin']['pruned']['kick']:g}"
        out(f"{label:<10} {100 * result['sparsity']:>8.2f}% {row['stream']:<15} {_rate(row['physical']):>22} "
            f"{_rate(row['lyapunov']):>22} {row['return_mean']:>7.1f} {mg:>7}")
    out(f"verdict ({result['criterion']}, risk {result['risk']}): {result['verdict']}")
    b = result["boundary"]
    out(f"boundaries: gate (confirmed) {100 * b['gate']:.2f} %, physical {100 * b['physical']:.2f} %, lyapunov "
        f"{100 * b['lyapunov']:.2f} % of TOLD (the sparsest verified point each part accepted); tests made "
        f"{result['tests_made']}")
    if result["backed_off"]:
        out(f"kept: {result['kept']} (the search's best candidate was {100 * result['candidates']['sparsity'][0]:.2f} "
            "%)")
    for pair in result["non_monotone"]:
        out(f"non-monotone ({pair['test']}): {100 * pair['passed_sparsity']:.2f} % passed, "
            f"{100 * pair['failed_sparsity']:.2f} % failed")
    out("verified points (kind: sparsity, physical, lyapunov, decision):")
    for r in result["verified_points"]:
        out(f"  {r['kind']:<8} {100 * r['sparsity']:>6.2f} %  {_rate(r['physical'])}  {_rate(r['lyapunov'])}  "
            f"{r['gate']['decision']}")
    out("boundary curve (alpha: sparsity, physical, lyapunov, V rejects physically stable, return):")
    for r in result["boundary_curve"]:
        out(f"  {r['alpha']:>5.3f} {100 * r['sparsity']:>6.2f} %  {_rate(r['physical'])}  {_rate(r['lyapunov'])}  "
            f"{_rate(r['v_rejects_physical'])}  {r['return_mean']:.1f}")
    out(f"max stable sparsity: {100 * result['max_stable_sparsity']:.2f} % of TOLD"
        + (f" (stated confidence {100 * result['stated_confidence']:.3g} %)" if result["stable"] else ""))
    if result.get("round_kept"):
        r = result["round_kept"]
        out(f"kept units of {', '.join(r['groups'])} rounded up to multiples of {r['multiple']}")
    if result.get("latency"):
        lat = result["latency"]
        out(f"latency budget {lat['budget_ms']:g} ms: predicted {lat['predicted_ms']:.3f} ms, measured p50 "
            f"{lat['measured_p50_ms']:.3f} ms (dense {lat['dense_measured_p50_ms']:.3f} ms) -> "
            f"{'meets it' if lat['meets_budget'] else 'MISSES it'}; this machine runs the dense controller at "
            f"{lat['speed_vs_profile']:.2f} x the profiled latency, at the profiled speed it "
            f"{'meets' if lat['meets_budget_at_profile_speed'] else 'misses'} it")
    nonzero = {k: round(c, 3) for k, c in result["coefficients"].items() if c > 0}
    out(f"coefficients: {nonzero or 'none'}")
    out(f"found (feasible in the search): {'yes' if result['found'] else 'NO'}")
    return lines
