"""After the search: the candidates, their sequential verification and the confirmation (COM-PACT, Sec.
"Experiments").

The search sees few episodes per controller, so its candidates are re-judged with the full verdict
(``compact_jax.lyapunov.verdict``) on streams of fresh starts the search never saw (``compact_jax.streams``):

1. ``search_candidates``: each generation's best feasible controller (or, if none was feasible, the best one) —
   rounded for deployment if asked (``pruning.round_kept_units``), so what is verified and saved is what will run —
   best score first, duplicates dropped;
2. ``verify`` → ``Verification``: a controller on the ``verification`` stream, tested *sequentially*
   (``lyapunov.sequential.SequentialTest``: rate ≤ 1 − risk against rate ≥ 1 − risk/2, stated α and β) on each part
   of the verdict and on the gate, ``chunk`` episodes at a time until every test has decided or the episodes run out.
   Every controller a run verifies (candidates, back-off probes) shares that stream, and the dense loop runs on it
   once, beside them (``DenseRuns``), for the comparison;
3. the **confirmation** (``verify`` on ``confirmation/<attempt>``): the one controller a run keeps, on starts no
   selection, fallback, probe or curve point touched — the stated confidence rests on it alone.

``judge`` is the search's own short check (the task's episodes, V and the angle), for the uniform sweeps.
``search_result`` assembles the numbers of a finished experiment for ``results.json``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from compact_jax.lyapunov.calibration import verdict_traces
from compact_jax.lyapunov.closed_loop import TRACE_FIELDS
from compact_jax.lyapunov.verdict import PARTS, VerdictConfig, episode_verdict, rate, summary
from compact_jax.pruning import removed_params, round_kept_units, sparsity
from compact_jax.search.cache import cached
from compact_jax.search.cmaes import SearchConfig
from compact_jax.search.evaluate import evaluate_population
from compact_jax.search.objective import TARGET, Objective
from compact_jax.search.problem import Problem, controller_sparsity
from compact_jax.search.state import Candidate, SearchState
from compact_jax.streams import episode_keys, stream_name

VERIFICATION_STREAM = "verification"
CONFIRMATION_STREAM = "confirmation"
CHUNK = 20  # verdict episodes per batch: one compiled program for every verification, probe and curve point
TESTS = ("gate",) + PARTS  # what a verification tests sequentially


@dataclasses.dataclass(frozen=True)
class Judgement:
    """The dense controller and ``P`` pruned ones on the same starts (the search's short check): per pruned
    controller, the fraction of the episodes stable for the dense loop on which it is stable too
    (``stable_on_dense_certified``, NaN when none is) and its mean return; ``raw``: ``evaluate_population``'s
    outputs, row 0 the dense one."""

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
    """What the search offers for verification, best score first: the candidates as found, the coefficients to
    verify (rounded for deployment if asked), their sparsity and score."""

    found: tuple[Candidate, ...]
    coefficients: tuple[np.ndarray, ...]
    sparsity: np.ndarray
    score: np.ndarray
    any_feasible: bool


def search_candidates(problem: Problem, objective: Objective, search: SearchState, round_kept: int | None = None,
                      round_groups: tuple[str, ...] = ()) -> Candidates:
    """Each generation's best feasible controller (the best overall if none was feasible), best score first, one
    per distinct (rounded) coefficient vector; with ``round_kept``, the kept units of ``round_groups`` rounded up to
    a multiple of ``round_kept`` (``ValueError`` if it can't)."""
    found = list(search.candidates or (search.best,))
    cs = [np.asarray(r.c, np.float32) for r in found]
    if round_kept is not None:
        try:
            cs = [round_kept_units(problem.groups, c, round_kept, tuple(round_groups)) for c in cs]
        except ValueError as e:
            raise ValueError(f"--round-kept: {e}") from e
    s = np.asarray([sparsity(problem.groups, problem.params, c) for c in cs], np.float32)
    returns = np.asarray([r.metrics.get("return_mean", 0.0) or 0.0 for r in found], np.float32)
    score = np.asarray(objective.score(s, {"return_mean": returns}), np.float64)
    order, seen = [], set()
    for i in np.argsort(score, kind="stable"):
        key = np.asarray(cs[i], np.float32).tobytes()
        if key not in seen:
            seen.add(key)
            order.append(int(i))
    return Candidates(tuple(found[i] for i in order), tuple(cs[i] for i in order), s[order], score[order],
                      bool(search.candidates))


# -- the full verdict on fresh starts ----------------------------------------------------------------------------
def finite_params(population) -> np.ndarray:
    """Per controller (leading axis), whether every parameter is finite."""
    leaves = [np.asarray(x).reshape(np.shape(x)[0], -1) for x in jax.tree_util.tree_leaves(population)]
    return np.all(np.concatenate([np.isfinite(x) for x in leaves], axis=1), axis=1)


def verdict_batch(problem: Problem, population, keys, verdict: VerdictConfig, margin: bool = False
                  ) -> dict[str, np.ndarray]:
    """Verdict (or, with ``margin``, margin) traces of ``population`` (params at the dense shapes with a leading
    axis) on ``keys``: ``VerdictTrace`` fields ``(P, K, ...)``, kept in the problem's trace cache."""
    s = problem.setup
    key = problem.batch_key("margin" if margin else "verdict", population, keys, verdict.to_dict())
    return cached(problem.trace_cache, key,
                  lambda: verdict_traces(problem.params, problem.v_variables, keys, env=s.env, cfg=s.cfg,
                                         lyap_cfg=s.lyap_cfg, controller=s.controller, verdict=verdict,
                                         population=population, margin=margin),
                  fields=TRACE_FIELDS)


def judge_verdict(problem: Problem, population, keys, verdict: VerdictConfig) -> dict[str, np.ndarray]:
    """Per-episode verdicts ``(P, K)`` of ``population`` on the verdict episodes ``keys``; non-finite parameters fail
    every episode."""
    tr = verdict_batch(problem, population, keys, verdict)
    out = episode_verdict(tr, problem.setup.criteria, problem.physical, verdict, problem.setup.env.episode_length,
                          finite_params(population))
    out["v"], out["angle"] = tr["v"], tr["angle"]
    return out


def one(params) -> Any:
    """``params`` with a leading axis of one."""
    return jax.tree.map(lambda x: jnp.asarray(x)[None], params)


def _cat(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts], axis=0) for k in parts[0]}


class DenseRuns:
    """The dense loop's verdict episodes on a stream, chunk by chunk as the verifications on that stream need them
    (computed once per run, then read again), on its first ``episodes`` starts (beyond them ``get`` is ``None``)."""

    def __init__(self, episodes: int = 10**9):
        self.episodes = episodes
        self._chunks: dict[tuple, dict[str, np.ndarray]] = {}

    def get(self, problem: Problem, keys, verdict: VerdictConfig, tag: tuple) -> dict[str, np.ndarray] | None:
        if tag[1] >= self.episodes:
            return None
        if tag not in self._chunks:
            got = judge_verdict(problem, one(problem.params), keys, verdict)
            self._chunks[tag] = {k: x[0] for k, x in got.items()}
        return self._chunks[tag]


@dataclasses.dataclass(frozen=True)
class Verification:
    """A controller's sequential verification on ``stream`` (up to ``requested`` episodes, ``episodes`` run).

    ``tests``: per test (``gate`` — the ``criterion`` —, ``physical``, ``lyapunov``) the episodes it used (up to its
    decision), its successes, rate, Clopper–Pearson interval and ``decision`` (``"accept"``, ``"reject"`` or ``None``:
    undecided when the episodes ran out); ``sequential``: the test's settings and exact error rates; ``pruned`` /
    ``dense``: ``verdict.summary`` of every episode run (the dense loop's only where it ran beside, ``None`` else);
    ``margin``: ``{"dense", "pruned", "kept"}`` when measured; V / angle trunk traces of the controller (and the
    dense loop's, if run)."""

    stream: str
    requested: int
    episodes: int
    criterion: str
    risk: float
    confidence: float
    tests: dict[str, dict[str, Any]]
    sequential: dict[str, Any]
    pruned: dict[str, Any]
    dense: dict[str, Any] | None
    v: np.ndarray
    angle: np.ndarray
    dense_v: np.ndarray | None = None
    dense_angle: np.ndarray | None = None
    alpha: float = 0.05
    margin: dict[str, Any] | None = None

    def accepted(self, test: str = "gate") -> bool:
        return self.tests[test]["decision"] == "accept"

    @property
    def margin_kept(self) -> bool:
        """The margin is within tolerance of the dense loop's, or was not asked for (the Lyapunov gate)."""
        return self.margin is None or bool(self.margin["kept"])

    @property
    def stable(self) -> bool:
        """The gate's sequential test accepted and, for a gate with the physical part, the margin was kept."""
        return self.accepted("gate") and (self.criterion == "lyapunov" or self.margin_kept)

    def with_margin(self, margin: dict[str, Any]) -> "Verification":
        return dataclasses.replace(self, margin=margin)

    def to_dict(self) -> dict[str, Any]:
        return {"stream": self.stream, "requested_episodes": self.requested, "episodes": self.episodes,
                "criterion": self.criterion, "risk": self.risk, "confidence": self.confidence, "alpha": self.alpha,
                "stable": self.stable, **{t: self.tests[t] for t in TESTS}, "sequential": self.sequential,
                "certified_rate": self.tests["gate"]["rate"], "certified_interval": self.tests["gate"]["interval"],
                "return_mean": self.pruned["return_mean"],
                "dense_return_mean": None if self.dense is None else self.dense["return_mean"],
                "margin": self.margin, "pruned": self.pruned, "dense": self.dense}

    def verdict_line(self, confidence: float | None = None) -> str:
        """The sentence a user signs, e.g. "stable: the certified rate is >= 95.0 % at 95 % confidence (sequential
        test accepted after 114 fresh episodes, 114 certified; physical 114/114, lyapunov 114/114)"."""
        g = self.tests["gate"]
        conf = self.confidence if confidence is None else confidence
        word = "stable" if self.stable else "NOT stable"
        margin = "" if self.margin is None else (
            f"; margin {self.margin['pruned']['kick']:g} rad/s vs dense {self.margin['dense']['kick']:g}"
            + ("" if self.margin["kept"] else " (NOT kept)"))
        decided = {"accept": "accepted", "reject": "rejected", None: "undecided"}[g["decision"]]
        return (f"{word}: the {self.criterion} rate is >= {100 * (1 - self.risk):.1f} % at {100 * conf:.3g} % "
                f"confidence — sequential test {decided} after {g['n']} fresh episodes ({g['k']} passed; physical "
                f"{self.tests['physical']['k']}/{self.tests['physical']['n']}, lyapunov "
                f"{self.tests['lyapunov']['k']}/{self.tests['lyapunov']['n']}){margin}")


def verify(problem: Problem, c, seed: int, verdict: VerdictConfig, stream: str = VERIFICATION_STREAM,
           index: int | None = None, controller=None, max_episodes: int | None = None,
           dense: DenseRuns | None = None, alpha: float | None = None, progress=None) -> Verification:
    """The controller pruned with ``c`` (or ``controller``: its params at the dense shapes, e.g. fine-tuned) on
    verdict episodes of ``stream`` (``/index``), ``CHUNK`` at a time, until the sequential test of every part and of
    the gate has decided (or ``max_episodes``, default ``verdict.max_episodes``, have run); with ``dense``, the dense
    loop on the same episodes beside it (on as many as ``dense`` runs); ``alpha``: the tests' error rate (default
    ``1 − confidence``). ``progress(done, passed)`` after each chunk: the episodes so far and the gate's passes."""
    test = verdict.sequential(max_episodes, alpha)
    name = stream_name(stream, index)
    keys = episode_keys(seed, stream, test.max_episodes, index)
    population = problem.pruned(np.asarray(c, np.float32)[None]) if controller is None else one(controller)
    parts, dense_parts, decisions = [], [], {}
    for lo in range(0, test.max_episodes, CHUNK):
        hi = min(test.max_episodes, lo + CHUNK)
        chunk_keys = keys[lo:hi] if hi - lo == CHUNK else keys[jnp.asarray(np.arange(lo, lo + CHUNK) % hi)]
        got = judge_verdict(problem, population, chunk_keys, verdict)
        parts.append({k: x[0][: hi - lo] for k, x in got.items()})
        d = None if dense is None else dense.get(problem, chunk_keys, verdict, (name, lo))
        if d is not None:
            dense_parts.append({k: x[: hi - lo] for k, x in d.items()})
        per = _cat(parts)
        if progress is not None:
            progress(hi, int(per["gate"].sum()))
        decisions = {t: test.decide(per[t]) for t in TESTS}
        if all(d["decision"] is not None for d in decisions.values()):
            break
    per = _cat(parts)
    tests = {t: {**rate(d["k"], d["n"], verdict.confidence), "decision": d["decision"]} for t, d in decisions.items()}
    dense_per = _cat(dense_parts) if dense_parts else None
    return Verification(
        stream=name, requested=test.max_episodes, episodes=int(per["gate"].size), criterion=verdict.criterion,
        risk=verdict.risk, confidence=verdict.confidence, tests=tests, sequential=test.summary(),
        pruned=summary(per, verdict.confidence), dense=None if dense_per is None else summary(dense_per,
                                                                                             verdict.confidence),
        v=per["v"], angle=per["angle"], dense_v=None if dense_per is None else dense_per["v"],
        dense_angle=None if dense_per is None else dense_per["angle"], alpha=test.alpha)


SCREEN = 4  # the best candidates screened before the first confirmation


def screen(problem: Problem, candidates: Candidates, seed: int, verdict: VerdictConfig, episodes: int = CHUNK,
           progress=None) -> np.ndarray:
    """The best candidates in turn (at most ``SCREEN``) on ``episodes`` fresh verdict episodes of the ``selection``
    stream until one passes the gate on every one (a cheap filter before a sequential test, not a verdict): per
    candidate ``True`` (passed), ``False`` (failed) — the ones after the first that passed, and beyond ``SCREEN``,
    are not screened (``False``). ``progress(text)`` after each candidate."""
    keys = episode_keys(seed, "selection", episodes)
    passed = np.zeros(len(candidates.found), bool)
    for i in range(min(SCREEN, len(candidates.found))):
        got = judge_verdict(problem, problem.pruned(np.asarray(candidates.coefficients[i], np.float32)[None]), keys,
                            verdict)
        passed[i] = bool(np.all(got["gate"][0]))
        if progress is not None:
            progress(f"  candidate {i + 1} ({100 * candidates.sparsity[i]:.1f} %): {int(got['gate'][0].sum())}/"
                     f"{episodes} passed the gate")
        if passed[i]:
            break
    return passed


def search_result(problem: Problem, objective: Objective, config: SearchConfig, search: SearchState,
                  candidates: Candidates, c, candidate: int | None) -> dict[str, Any]:
    """The numbers of a finished coefficient search for ``results.json``: the saved controller ``c`` (``candidate``:
    its index among ``candidates``, ``None`` for a back-off probe or the dense loop) and the search."""
    groups = problem.groups
    chosen = candidates.found[0 if candidate is None else candidate]
    c = np.asarray(c, np.float32)
    controller_total, controller_sparse = controller_sparsity(groups, c, problem.setup.controller)
    s_chosen = float(sparsity(groups, problem.params, jnp.asarray(c)))
    return {
        **({"target": [objective.target_low, objective.target_high],
            "in_target": bool(objective.gap(s_chosen) <= 0)} if objective.kind == TARGET else {}),
        "found": candidates.any_feasible,
        "sparsity": s_chosen,
        "removed_params": int(removed_params(groups, c)),
        "total_params": groups.total_params,
        "controller_params": controller_total,
        "controller_sparsity": controller_sparse,
        "coefficients": {g.name: float(c[i]) for i, g in enumerate(groups)},
        "searched_groups": list(problem.space.names),
        "stable_in_search": bool(chosen.metrics["all_stable"]),
        "search_metrics": chosen.metrics,
        "candidates": {"count": len(candidates.found), "sparsity": candidates.sparsity.round(6).tolist(),
                       "generation": [r.generation for r in candidates.found],
                       "search_sparsity": [round(float(r.sparsity), 6) for r in candidates.found]},
        "search": {**dataclasses.asdict(config), "evaluations": len(search.evaluated),
                   "generations_done": search.generations_done,
                   "generation_wall_s": [r.wall_s for r in search.rows]},
    }
