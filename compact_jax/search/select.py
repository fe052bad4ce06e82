"""After the search: pick the controller on fresh episodes, verify it on others (COM-PACT, Sec. "Experiments").

The search sees few episodes per controller, so its pick is re-judged. Three disjoint streams of starts
(``problem.episode_keys``: 0 the search's, 1 the selection's, 2 the verification's) keep the choice and the report
off the episodes they were made on:

1. ``search_candidates``: each generation's best feasible controller (or, if none was feasible, the best one), with
   its coefficients — rounded for deployment if asked (``pruning.round_kept_units``), so what is selected, verified
   and saved is what will run;
2. ``select_candidate`` → ``Selection``: every candidate on ``episodes`` fresh starts; the best by the objective's
   score among those stable wherever V certifies the dense loop (else the most stable one);
3. ``verify`` → ``Verification``: the pick and the dense agent on other fresh starts.

Each step is a pure function of the problem, the coefficients and a seed; ``judge`` is the evaluation they share
(one vmapped call of ``evaluate_population`` with the dense controller as row 0). ``search_result`` assembles the
numbers of a finished experiment for ``results.json``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from compact_jax.lyapunov.calibration import verdict_traces
from compact_jax.lyapunov.verdict import VerdictConfig, episode_verdict, rate, stable_at_risk, summary
from compact_jax.pruning import removed_params, round_kept_units, sparsity
from compact_jax.search.cache import cached
from compact_jax.search.cmaes import SearchConfig
from compact_jax.search.evaluate import evaluate_population
from compact_jax.search.objective import TARGET, Objective
from compact_jax.search.problem import Problem, controller_sparsity, episode_keys
from compact_jax.search.state import Candidate, SearchState

SELECTION_STREAM = 1
VERIFICATION_STREAM = 2


@dataclasses.dataclass(frozen=True)
class Judgement:
    """The dense controller and ``P`` pruned ones on the same starts: per pruned controller, the fraction of the
    episodes where V certifies the dense loop on which it is stable too (``stable_on_dense_certified``, NaN when V
    certifies none) and its mean return; ``raw``: ``evaluate_population``'s outputs, row 0 the dense one."""

    stable_on_dense_certified: np.ndarray
    return_mean: np.ndarray
    raw: dict[str, Any]

    @property
    def stable_on_certified(self) -> np.ndarray:
        """``stable_on_dense_certified`` with NaN (nothing certified) as 0."""
        return np.nan_to_num(self.stable_on_dense_certified, nan=0.0)


def judge(problem: Problem, cs, keys, controllers=None) -> Judgement:
    """The dense controller and those pruned with each of the coefficient vectors ``cs`` (compensated, from the
    problem's base) on the episodes ``keys``; or, with ``controllers`` (params at the dense shapes with a leading
    axis, e.g. fine-tuned), those."""
    pruned = problem.pruned(np.stack([np.asarray(ci, np.float32) for ci in cs])) if controllers is None else controllers
    both = jax.tree.map(lambda d, p: jnp.concatenate([d[None], p]), problem.params, pruned)
    out = jax.tree.map(np.asarray, evaluate_population(both, problem.params, problem.v_variables, keys,
                                                       problem.setup))
    stable = out["per_episode"]["stable"].astype(bool)
    certified = stable[0]
    on_certified = stable[1:, certified].mean(axis=1) if certified.any() else np.full(len(cs), np.nan)
    return Judgement(on_certified, out["aggregate"]["return_mean"][1:], out)


@dataclasses.dataclass(frozen=True)
class Candidates:
    """What the search offers for selection: the candidates as found, the coefficients to judge (rounded for
    deployment if asked) and their sparsity."""

    found: tuple[Candidate, ...]
    coefficients: tuple[np.ndarray, ...]
    sparsity: np.ndarray
    any_feasible: bool


def search_candidates(problem: Problem, search: SearchState, round_kept: int | None = None,
                      round_groups: tuple[str, ...] = ()) -> Candidates:
    """Each generation's best feasible controller (the best overall if none was feasible); with ``round_kept``, its
    kept units of ``round_groups`` rounded up to a multiple of ``round_kept`` (``ValueError`` if it can't)."""
    found = search.candidates or (search.best,)
    cs = [np.asarray(r.c, np.float32) for r in found]
    s = np.asarray([r.sparsity for r in found], np.float32)
    if round_kept is not None:
        try:
            cs = [round_kept_units(problem.groups, c, round_kept, tuple(round_groups)) for c in cs]
        except ValueError as e:
            raise ValueError(f"--round-kept: {e}") from e
        s = np.asarray([sparsity(problem.groups, problem.params, c) for c in cs], np.float32)
    return Candidates(tuple(found), tuple(cs), s, bool(search.candidates))


# -- the full verdict (``compact_jax.lyapunov.verdict``): task + hold + kick, on fresh starts --------------------
def finite_params(population) -> np.ndarray:
    """Per controller (leading axis), whether every parameter is finite."""
    leaves = [np.asarray(x).reshape(np.shape(x)[0], -1) for x in jax.tree_util.tree_leaves(population)]
    return np.all(np.concatenate([np.isfinite(x) for x in leaves], axis=1), axis=1)


@dataclasses.dataclass(frozen=True)
class VerdictJudgement:
    """The dense controller (row 0) and ``P`` others on the same verdict episodes: ``per_episode`` verdicts
    (``verdict.episode_verdict``, arrays ``(P+1, K)``) and the V / angle traces."""

    per_episode: dict[str, np.ndarray]
    v: np.ndarray
    angle: np.ndarray

    @property
    def dense_certified(self) -> np.ndarray:
        return self.per_episode["certified"][0]

    def failures(self) -> np.ndarray:
        """Per pruned controller, the episodes certified for the dense loop on which it is not certified."""
        return np.sum(self.dense_certified[None] & ~self.per_episode["certified"][1:], axis=1)


def verdict_judge(problem: Problem, cs, keys, controllers=None, verdict: VerdictConfig = VerdictConfig()
                  ) -> VerdictJudgement:
    """The dense controller and those pruned with ``cs`` (or ``controllers``: params at the dense shapes with a
    leading axis) on the verdict episodes ``keys``; non-finite parameters fail every episode."""
    pruned = problem.pruned(np.stack([np.asarray(ci, np.float32) for ci in cs])) if controllers is None else controllers
    both = jax.tree.map(lambda d, p: jnp.concatenate([d[None], p]), problem.params, pruned)
    setup = problem.setup
    tr = cached(problem.trace_cache, problem.batch_key("verdict", both, keys, verdict.to_dict()),
                lambda: verdict_traces(problem.params, problem.v_variables, keys, env=setup.env, cfg=setup.cfg,
                                       lyap_cfg=setup.lyap_cfg, controller=setup.controller, verdict=verdict,
                                       population=both))
    per_episode = episode_verdict(tr["v"], tr["angle"], tr["velocity"], tr["reward"], tr["invalid"],
                                  setup.criteria, verdict, setup.env.episode_length, finite_params(both))
    return VerdictJudgement(per_episode, tr["v"], tr["angle"])


def _chunks(n: int, size: int):
    return [(i, min(n, i + size)) for i in range(0, n, size)]


@dataclasses.dataclass(frozen=True)
class Selection:
    """The candidates tested sequentially on up to ``episodes`` fresh starts, each dropped at its first failure (an
    episode certified for the dense loop on which it is not): ``ok`` the survivors, ``tested`` the episodes each saw,
    and the ``pick`` — the best by score among the survivors, else the candidate that lasted longest (``found`` is
    False then)."""

    candidates: Candidates
    episodes: int
    ok: np.ndarray
    tested: np.ndarray
    return_mean: np.ndarray
    found: bool
    pick: int
    score: np.ndarray | None = None

    @property
    def chosen(self) -> Candidate:
        """The picked candidate as the search found it."""
        return self.candidates.found[self.pick]

    @property
    def coefficients(self) -> np.ndarray:
        """The picked controller's coefficients (rounded if the candidates were)."""
        return self.candidates.coefficients[self.pick]

    @property
    def sparsity(self) -> float:
        return float(self.candidates.sparsity[self.pick])


def select_candidate(problem: Problem, objective: Objective, candidates: Candidates, seed: int, episodes: int,
                     verdict: VerdictConfig = VerdictConfig(), chunk: int = 10) -> Selection:
    """Test the candidates on ``episodes`` starts of the selection stream, ``chunk`` at a time, with the full
    verdict; a candidate leaves at its first failure (cheap where most fail), so the pick has passed every one."""
    n = len(candidates.coefficients)
    keys = episode_keys(seed, SELECTION_STREAM, episodes)
    alive, tested = np.ones(n, bool), np.zeros(n, int)
    returns = [[] for _ in range(n)]
    for lo, hi in _chunks(episodes, chunk):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        j = verdict_judge(problem, [candidates.coefficients[i] for i in idx], keys[lo:hi], verdict=verdict)
        fails = j.failures()
        for row, i in enumerate(idx):
            tested[i] += hi - lo
            returns[i] += j.per_episode["return"][row + 1].tolist()
            alive[i] = fails[row] == 0
    mean_return = np.asarray([np.mean(r) if r else np.nan for r in returns])
    ok = alive & (tested == episodes)
    score = np.asarray(objective.score(candidates.sparsity, {"return_mean": np.nan_to_num(mean_return)}))
    found = candidates.any_feasible and bool(ok.any())
    pick = int(np.argmin(np.where(ok, score, np.inf))) if found else int(np.lexsort((score, -tested))[0])
    return Selection(candidates, episodes, ok, tested, mean_return, found, pick, score)


@dataclasses.dataclass(frozen=True)
class Verification:
    """A controller next to the dense one on fresh verdict episodes of a ``stream``, run ``chunk`` at a time until
    ``requested`` or until the verdict can no longer pass (``stopped_early``). ``certified_on``: its certified
    episodes among those certified for the dense loop, with the Clopper–Pearson interval; ``stable``: the lower
    bound clears ``1 − risk``; ``dense`` / ``pruned``: ``verdict.summary`` of every episode run (with the names the
    tables read: ``stable_fraction`` = certified, ``settled_fraction``, ``violations``, ``return_mean``); ``margin``:
    the disturbance margins (``{"dense", "pruned"}``, kicks in rad/s) if measured; V / angle traces (dense row 0)."""

    episodes: int
    requested: int
    stream: int
    risk: float
    dense: dict[str, Any]
    pruned: dict[str, Any]
    certified_on: dict[str, Any]
    stopped_early: bool
    v: np.ndarray
    angle: np.ndarray
    margin: dict[str, Any] | None = None
    confidence: float = 0.95

    @property
    def dense_certified_episodes(self) -> int:
        return self.certified_on["n"]

    @property
    def pruned_stable_on_certified(self) -> float | None:
        return self.certified_on["rate"]

    @property
    def stable(self) -> bool:
        return stable_at_risk(self.certified_on["k"], self.certified_on["n"], self.risk, self.confidence)

    @property
    def no_worse_than_dense(self) -> bool:
        return bool(self.pruned["stable_fraction"] >= self.dense["stable_fraction"])

    def with_margin(self, margin: dict[str, Any]) -> "Verification":
        return dataclasses.replace(self, margin=margin)

    def of_dense(self) -> "Verification":
        """The dense loop's own verification on the same episodes (the answer when nothing pruned passes)."""
        n = self.certified_on["n"]
        return dataclasses.replace(self, pruned=self.dense, certified_on=rate(n, n, self.confidence),
                                   stopped_early=False, v=self.v[:1].repeat(2, axis=0),
                                   angle=self.angle[:1].repeat(2, axis=0))

    def to_dict(self) -> dict[str, Any]:
        lo, hi = self.certified_on["interval"]
        return {"episodes": self.episodes, "requested_episodes": self.requested, "seed_stream": self.stream,
                "stopped_early": self.stopped_early, "risk": self.risk,
                "dense_certified_episodes": self.dense_certified_episodes,
                "certified_rate": self.pruned_stable_on_certified, "certified_interval": [lo, hi],
                "settled_rate": self.pruned["settled_fraction"], "return_mean": self.pruned["return_mean"],
                "dense_return_mean": self.dense["return_mean"], "margin": self.margin, "stable": self.stable,
                "dense": self.dense, "pruned": self.pruned,
                "pruned_stable_on_certified": self.pruned_stable_on_certified,
                "no_worse_than_dense": self.no_worse_than_dense}

    def verdict_line(self) -> str:
        """The sentence a user signs, e.g. "stable on 100/100 fresh episodes: certified rate ≥ 97.0 % at 95 %
        confidence"."""
        k, n = self.certified_on["k"], self.certified_on["n"]
        lo = self.certified_on["lower_bound"]
        word = "stable" if self.stable else "NOT stable"
        early = f" (stopped after {self.episodes} of {self.requested}: it can no longer pass)" if self.stopped_early else ""
        return (f"{word} on {k}/{n} fresh episodes where the dense loop is certified: certified rate >= "
                f"{100 * lo:.1f} % at {100 * self.confidence:g} % confidence (needs >= {100 * (1 - self.risk):.1f} %)"
                f"{early}")


def _table(per_episode: dict[str, np.ndarray], row: int, confidence: float = 0.95) -> dict[str, Any]:
    m = {k: v[row] for k, v in per_episode.items()}
    out = summary(m, confidence)
    out.update(stable_fraction=out["certified"]["rate"], settled_fraction=out["settled"]["rate"],
               angle_settled_fraction=out["settled"]["rate"],
               violations=int(np.sum(m["violations"])), all_stable=bool(np.all(m["certified"])))
    return out


def verify(problem: Problem, c, seed: int, episodes: int, controller=None, verdict: VerdictConfig = VerdictConfig(),
           stream: int = VERIFICATION_STREAM, chunk: int = 20, early_stop: bool = True) -> Verification:
    """The controller pruned with ``c`` (or ``controller``: its params at the dense shapes, e.g. fine-tuned) and the
    dense one on up to ``episodes`` verdict episodes of ``stream``, ``chunk`` at a time; with ``early_stop`` it stops
    once the verdict can no longer pass even if every remaining episode did."""
    controllers = None if controller is None else jax.tree.map(lambda x: jnp.asarray(x)[None], controller)
    keys = episode_keys(seed, stream, episodes)
    parts = []
    stopped = False
    for lo, hi in _chunks(episodes, chunk):
        parts.append(verdict_judge(problem, [c], keys[lo:hi], controllers, verdict))
        per = {k: np.concatenate([p.per_episode[k] for p in parts], axis=1) for k in parts[0].per_episode}
        on = per["certified"][0]
        k_on, n_on = int(np.sum(on & per["certified"][1])), int(on.sum())
        rest = episodes - hi
        if early_stop and rest > 0 and not stable_at_risk(k_on + rest, n_on + rest, verdict.risk, verdict.confidence):
            stopped = True
            break
    run = per["certified"].shape[1]
    return Verification(
        episodes=run, requested=episodes, stream=stream, risk=verdict.risk,
        dense=_table(per, 0, verdict.confidence), pruned=_table(per, 1, verdict.confidence),
        certified_on=rate(k_on, n_on, verdict.confidence), stopped_early=stopped, confidence=verdict.confidence,
        v=np.concatenate([p.v for p in parts], axis=1), angle=np.concatenate([p.angle for p in parts], axis=1))


def search_result(problem: Problem, objective: Objective, config: SearchConfig, search: SearchState,
                  selection: Selection, verification: Verification, certification: dict,
                  round_kept: dict | None, c=None, candidate: int | None = -1) -> dict[str, Any]:
    """The numbers of a finished coefficient search for ``results.json`` (the CLI adds what names the run).

    ``round_kept``: ``{"multiple", "groups"}`` when the candidates were rounded, else ``None``.
    """
    # ``candidate``: the index of the saved candidate (default the pick; None: a controller the search did not
    # offer, a back-off probe -- then ``round_kept.search_*`` and ``search_metrics`` describe the pick it came from)
    groups = problem.groups
    chosen = selection.chosen if candidate in (-1, None) else selection.candidates.found[candidate]
    c = selection.coefficients if c is None else np.asarray(c, np.float32)
    controller_total, controller_sparse = controller_sparsity(groups, c, problem.setup.controller)
    s_chosen = float(sparsity(groups, problem.params, jnp.asarray(c)))
    return {
        **({"target": [objective.target_low, objective.target_high],
            "in_target": bool(objective.gap(s_chosen) <= 0)} if objective.kind == TARGET else {}),
        "found": selection.found,
        "sparsity": s_chosen,
        "removed_params": int(removed_params(groups, c)),
        "total_params": groups.total_params,
        "controller_params": controller_total,
        "controller_sparsity": controller_sparse,
        "coefficients": {g.name: float(c[i]) for i, g in enumerate(groups)},
        "searched_groups": list(problem.space.names),
        "round_kept": None if round_kept is None else {
            **round_kept, "search_sparsity": float(chosen.sparsity),
            "search_coefficients": {g.name: float(chosen.c[i]) for i, g in enumerate(groups)}},
        "stable_in_search": bool(chosen.metrics["all_stable"]),
        "search_metrics": chosen.metrics,
        "selection": {"episodes": selection.episodes, "seed_stream": SELECTION_STREAM,
                      "candidates": len(selection.candidates.found),
                      "candidates_stable": int(selection.ok.sum()), "picked_generation": chosen.generation,
                      "picked_sparsity": selection.sparsity, "passed": selection.ok.tolist(),
                      "episodes_tested": selection.tested.tolist(),
                      "return_mean": [None if not np.isfinite(r) else round(float(r), 2)
                                      for r in selection.return_mean],
                      "sparsity": selection.candidates.sparsity.round(6).tolist()},
        "verification": verification.to_dict(),
        "stable": verification.stable,
        "stable_all_episodes": bool(verification.pruned["all_stable"]),
        "verdict": verification.verdict_line(),
        "return_mean": verification.pruned["return_mean"],
        "dense_return_mean": verification.dense["return_mean"],
        "certified_starts": certification,
        "search": {**dataclasses.asdict(config), "evaluations": len(search.evaluated),
                   "generations_done": search.generations_done,
                   "generation_wall_s": [r.wall_s for r in search.rows]},
    }
