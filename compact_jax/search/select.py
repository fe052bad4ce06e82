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

from compact_jax.lyapunov.metrics import controller_entry
from compact_jax.pruning import removed_params, round_kept_units, sparsity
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


@dataclasses.dataclass(frozen=True)
class Selection:
    """The candidates judged on ``episodes`` fresh starts: which were stable wherever V certifies the dense loop
    (``ok``), and the ``pick`` — the best by score among those, else the most stable (``found`` is False then)."""

    candidates: Candidates
    episodes: int
    judgement: Judgement
    ok: np.ndarray
    found: bool
    pick: int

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


def select_candidate(problem: Problem, objective: Objective, candidates: Candidates, seed: int,
                     episodes: int) -> Selection:
    """Judge every candidate on ``episodes`` starts of the selection stream and pick one."""
    judgement = judge(problem, candidates.coefficients, episode_keys(seed, SELECTION_STREAM, episodes))
    stable = judgement.stable_on_certified
    ok = stable >= 1.0
    score = np.asarray(objective.score(candidates.sparsity, {"return_mean": judgement.return_mean}))
    found = candidates.any_feasible and bool(ok.any())
    pick = int(np.argmin(np.where(ok, score, np.inf))) if found else int(np.lexsort((score, -stable))[0])
    return Selection(candidates, episodes, judgement, ok, found, pick)


@dataclasses.dataclass(frozen=True)
class Verification:
    """The picked controller next to the dense one on ``episodes`` starts of the verification stream:
    ``dense`` / ``pruned`` metrics (``controller_entry``), the episodes where V certifies the dense loop, the
    fraction of those on which the pruned one is stable (``None`` if V certifies none), and the V / angle traces
    (dense row 0) for the figure."""

    episodes: int
    dense: dict[str, Any]
    pruned: dict[str, Any]
    dense_certified_episodes: int
    pruned_stable_on_certified: float | None
    v: np.ndarray
    angle: np.ndarray

    @property
    def stable(self) -> bool:
        """Stable in every verification episode on which V certifies the dense loop (and V certifies one)."""
        return self.pruned_stable_on_certified is not None and self.pruned_stable_on_certified >= 1.0

    @property
    def no_worse_than_dense(self) -> bool:
        return bool(self.pruned["stable_fraction"] >= self.dense["stable_fraction"])

    def to_dict(self) -> dict[str, Any]:
        return {"episodes": self.episodes, "seed_stream": VERIFICATION_STREAM, "dense": self.dense,
                "pruned": self.pruned, "dense_certified_episodes": self.dense_certified_episodes,
                "pruned_stable_on_certified": self.pruned_stable_on_certified,
                "no_worse_than_dense": self.no_worse_than_dense}


def verify(problem: Problem, c, seed: int, episodes: int, controller=None) -> Verification:
    """The controller pruned with ``c`` (or ``controller``: its params at the dense shapes, e.g. fine-tuned) and
    the dense one on ``episodes`` starts of the verification stream."""
    controllers = None if controller is None else jax.tree.map(lambda x: jnp.asarray(x)[None], controller)
    judgement = judge(problem, [c], episode_keys(seed, VERIFICATION_STREAM, episodes), controllers)
    raw, kept = judgement.raw, judgement.stable_on_dense_certified[0]
    return Verification(
        episodes=episodes,
        dense=controller_entry(raw["aggregate"], 0),
        pruned=controller_entry(raw["aggregate"], 1),
        dense_certified_episodes=int(np.asarray(raw["per_episode"]["stable"][0]).sum()),
        pruned_stable_on_certified=None if np.isnan(kept) else float(kept),
        v=raw["v"],
        angle=raw["angle"],
    )


def search_result(problem: Problem, objective: Objective, config: SearchConfig, search: SearchState,
                  selection: Selection, verification: Verification, certification: dict,
                  round_kept: dict | None) -> dict[str, Any]:
    """The numbers of a finished coefficient search for ``results.json`` (the CLI adds what names the run).

    ``round_kept``: ``{"multiple", "groups"}`` when the candidates were rounded, else ``None``.
    """
    groups, c, chosen = problem.groups, selection.coefficients, selection.chosen
    controller_total, controller_sparse = controller_sparsity(groups, c, problem.setup.controller)
    s_chosen = selection.sparsity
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
                      "stable_on_certified": selection.judgement.stable_on_certified.round(4).tolist(),
                      "sparsity": selection.candidates.sparsity.round(6).tolist()},
        "verification": verification.to_dict(),
        "stable": verification.stable,
        "stable_all_episodes": bool(verification.pruned["all_stable"]),
        "return_mean": verification.pruned["return_mean"],
        "dense_return_mean": verification.dense["return_mean"],
        "certified_starts": certification,
        "search": {**dataclasses.asdict(config), "evaluations": len(search.evaluated),
                   "generations_done": search.generations_done,
                   "generation_wall_s": [r.wall_s for r in search.rows]},
    }
