"""The boundary a run reports: candidates verified in turn, a back-off that does not assume monotonicity, a
confirmation on untouched starts, both parts' boundaries and the curve around them (COM-PACT, Sec. "Experiments",
Table 3 along the found direction).

``find_boundary`` screens the search's best candidates on one batch of fresh episodes (a filter, not a verdict), then
tests the best survivor with the full verdict and a sequential test (``select.verify``) on ``confirmation/0`` —
starts no other test touches, and the candidate was fixed before that test, so a pass is its **confirmation** — and
asks it to keep the dense loop's disturbance margin within tolerance. If it fails, the other candidates best first,
then the back-off's probes — a bisection along the segment from the dense loop to the best candidate, coefficients
``α·c``, ``α ∈ [0, 1]``, to a resolution in sparsity — are tested on the ``verification`` stream, and the sparsest that
passed is confirmed on ``confirmation/1`` (the next on ``confirmation/2``: at most ``MAX_CONFIRMATIONS`` attempts).
The attempts share the stated error rate (``CONFIRMATION_SHARES``: ½, ¼, ¼ of ``1 − confidence``; Bonferroni), so
the stated confidence holds whatever the run had to try. The bisection is a heuristic: the rate along the segment
need not fall monotonically, so every tested point is kept and the **non-monotone** ones reported (a rejected point
less sparse than one that passed). ``α = 0`` is the dense loop, the answer when nothing is confirmed.

``boundary`` per test (``gate``, ``physical``, ``lyapunov``): the sparsest point whose test accepted — what the
certificate's conservatism costs is the gap between the physical and the Lyapunov boundary. The curve
(``boundary_curve``) measures the segment on a grid of ``α`` on one stream of its own (every point on the same starts,
so the points compare pairwise): each test's rate with its interval, and how often V rejects a physically stable
episode.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from compact_jax.lyapunov.verdict import VerdictConfig, margin, margin_branch_kicks, margin_kept, summary
from compact_jax.pruning import sparsity
from compact_jax.search.problem import Problem
from compact_jax.search.select import (CHUNK, CONFIRMATION_STREAM, SCREEN, TESTS, Candidates, DenseRuns,
                                       Verification, finite_params, judge_verdict, one, screen, verdict_batch, verify)
from compact_jax.streams import episode_keys

CURVE_ALPHAS = (0.25, 0.5, 0.75, 1.25)
FALLBACKS = 3  # candidates verified after the best one, before the back-off
MAX_CONFIRMATIONS = 3
# the share of the stated error rate (1 − confidence) each confirmation attempt spends: half on the first, a quarter
# on each later one, so the stated confidence holds whatever the run had to try (Bonferroni)
CONFIRMATION_SHARES = (0.5, 0.25, 0.25)

Rounder = Callable[[np.ndarray], np.ndarray]  # coefficients -> deployable coefficients (e.g. rounded widths)


@dataclasses.dataclass(frozen=True)
class Point:
    """A verified controller on the segment: ``alpha`` (of the best candidate's direction; candidates other than it
    have ``None``), its coefficients, sparsity, verification and ``kind`` (``pick``, ``fallback``, ``probe``)."""

    alpha: float | None
    coefficients: np.ndarray
    sparsity: float
    verification: Verification
    kind: str
    candidate: int | None = None

    def to_dict(self) -> dict[str, Any]:
        v = self.verification
        return {"alpha": self.alpha, "sparsity": self.sparsity, "kind": self.kind, "episodes": v.episodes,
                "stable": v.stable, **{t: v.tests[t] for t in TESTS},
                "v_rejects_physical": v.pruned["v_rejects_physical"], "return_mean": v.pruned["return_mean"]}


def along(problem: Problem, c, alpha: float, rounder: Rounder | None = None) -> np.ndarray:
    """``α·c`` (clipped to the search space's largest coefficient on the searched groups), made deployable."""
    c = np.asarray(c, np.float32)
    scaled = np.clip(alpha * c, 0.0, np.maximum(c, problem.space.max_coefficient)).astype(np.float32)
    return scaled if rounder is None else np.asarray(rounder(scaled), np.float32)


def s_of(problem: Problem, c) -> float:
    return float(sparsity(problem.groups, problem.params, jnp.asarray(c)))


def measure_margins(problem: Problem, controllers: list, seed: int, verdict: VerdictConfig) -> list[dict]:
    """The disturbance margin (``verdict.margin``) of each controller (params at the dense shapes), on the
    ``margin`` stream's ``margin_starts`` starts (the same for every controller), each pushed by every size, both
    signs, from its held state."""
    keys = episode_keys(seed, "margin", verdict.margin_starts)
    kicks = margin_branch_kicks(verdict)
    out = []
    for params in controllers:
        population = one(params)
        tr = verdict_batch(problem, population, keys, verdict, margin=True)
        out.append(margin(kicks, tr["branch_angle"][0], problem.setup.criteria.hold, finite_params(population)[0],
                          verdict.confidence))
    return out


def bisect(probe: Callable[[float, int], tuple[bool, float]], s_fail: float, resolution: float,
           max_probes: int = 12) -> tuple[float, list[tuple[float, bool, float]]]:
    """The largest ``α ∈ [0, 1]`` found to pass, by bisection between ``α = 0`` (passes, sparsity 0) and ``α = 1``
    (failed, sparsity ``s_fail``) until the passing and failing ends' sparsities differ by at most ``resolution``.
    ``probe(α, i) -> (passes, sparsity)`` judges the ``i``-th probe. Returns it and every probe ``(α, passes, s)``.
    A heuristic where the pass rate is not monotone along the segment: the caller reports what it saw."""
    lo, hi, s_lo, s_hi = 0.0, 1.0, 0.0, float(s_fail)
    probes = []
    while s_hi - s_lo > resolution and len(probes) < max_probes:
        mid = 0.5 * (lo + hi)
        passes, s = probe(mid, len(probes))
        probes.append((mid, bool(passes), float(s)))
        if passes:
            lo, s_lo = mid, s
        else:
            hi, s_hi = mid, s
    return lo, probes


def non_monotone(points: list[Point], test: str = "gate") -> list[dict]:
    """The tested points whose ``test`` was rejected although a sparser point passed it: where the rate along the
    segment is not monotone (each with the sparsest point that passed)."""
    passed = [p for p in points if p.verification.accepted(test)]
    out = []
    for lo in points:
        if lo.verification.tests[test]["decision"] != "reject":
            continue
        above = [p for p in passed if p.sparsity > lo.sparsity]
        if above:
            hi = max(above, key=lambda p: p.sparsity)
            out.append({"test": test, "failed_sparsity": lo.sparsity, "failed_kind": lo.kind,
                        "passed_sparsity": hi.sparsity, "passed_kind": hi.kind})
    return out


def boundary_curve(problem: Problem, c, seed: int, episodes: int, verdict: VerdictConfig,
                   rounder: Rounder | None = None, alphas=CURVE_ALPHAS, progress=None) -> list[dict]:
    """The grid points ``α ∈ alphas`` of the segment from the dense loop to ``c``, each on the same ``episodes``
    starts of the ``curve`` stream (rates per test with their intervals, not a pass/fail); ``progress(text)`` after
    each point."""
    n = max(CHUNK, -(-episodes // CHUNK) * CHUNK)
    keys = episode_keys(seed, "curve", n)
    rows = []
    for a in alphas:
        ca = along(problem, c, a, rounder)
        population = problem.pruned(ca[None])
        parts = [judge_verdict(problem, population, keys[lo:lo + CHUNK], verdict) for lo in range(0, n, CHUNK)]
        per = {k: np.concatenate([p[k][0] for p in parts])[:episodes] for k in parts[0]}
        sm = summary(per, verdict.confidence)
        rows.append({"alpha": float(a), "sparsity": s_of(problem, ca), "kind": "grid", "episodes": episodes,
                     **{t: sm[t] for t in TESTS}, "v_rejects_physical": sm["v_rejects_physical"],
                     "return_mean": sm["return_mean"]})
        if progress is not None:
            progress(f"curve point alpha {a:.2f} ({100 * rows[-1]['sparsity']:.1f} %): gate "
                     f"{sm['gate']['k']}/{sm['gate']['n']}")
    return rows


@dataclasses.dataclass(frozen=True)
class Boundary:
    """What ``find_boundary`` found: the kept controller (``coefficients``, ``kind``, ``candidate``), its
    ``confirmation`` (``None`` for the dense loop), every verified point, the per-test boundaries, the curve,
    the non-monotone pairs, the confirmation attempts and the count of tests made."""

    coefficients: np.ndarray
    sparsity: float
    kind: str
    candidate: int | None
    confirmation: Verification | None
    confirmations: list[dict]
    points: list[Point]
    boundaries: dict[str, float | None]
    curve: list[dict]
    non_monotone: list[dict]
    tests_made: dict[str, int]
    dense_margin: dict
    stated_confidence: float

    @property
    def confirmed(self) -> bool:
        return self.confirmation is not None and self.confirmation.stable

    @property
    def verification(self) -> Verification:
        """The first test of the kept controller (the pick's is its confirmation; a fallback's or a probe's is on
        the verification stream), or the pick's when the dense loop is kept."""
        return next((p.verification for p in self.points if p.kind == self.kind and p.sparsity == self.sparsity),
                    self.points[0].verification)


def find_boundary(problem: Problem, candidates: Candidates, seed: int, verdict: VerdictConfig, *,
                  curve_episodes: int, resolution: float = 0.01, rounder: Rounder | None = None, tuned=None,
                  dense_episodes: int = CHUNK, progress=None) -> Boundary:
    """The kept controller and what surrounds it (module docstring): the ``SCREEN`` best candidates are screened on
    one batch of the ``selection`` stream (``select.screen``), the best that survived (else the best; with
    ``tuned``, the fine-tuned first candidate, never backed off) is tested on ``confirmation/0`` — fixed before that
    test, so a pass there is its confirmation; if it fails, the other candidates (up to ``FALLBACKS``) and then the
    back-off's probes are tested on the ``verification`` stream, and the sparsest that passed is confirmed on
    ``confirmation/1`` (then the next on ``confirmation/2``: ``MAX_CONFIRMATIONS`` attempts in all, each spending its
    ``CONFIRMATION_SHARES`` of the error rate). The dense loop runs beside every confirmation on its first
    ``dense_episodes`` starts (the kept controller's comparison on the same starts). ``progress(text)`` names each
    phase."""
    say = progress or (lambda text: None)

    def chunk(done, passed):  # a line per verdict chunk: no phase is silent for long
        say(f"  {done} episodes, {passed} passed the gate")
    dense = DenseRuns(dense_episodes)
    points: list[Point] = []
    attempts: list[dict] = []
    c_pick = np.asarray(candidates.coefficients[0], np.float32)
    say("margin of the dense loop")
    dense_margin = measure_margins(problem, [problem.params], seed, verdict)[0]

    def confirm(point: Point, controller=None) -> Verification:
        attempt = len(attempts)
        say(f"confirming {100 * point.sparsity:.1f} % on fresh starts (attempt {attempt + 1})")
        v = verify(problem, point.coefficients, seed, verdict, CONFIRMATION_STREAM, attempt, controller=controller,
                   dense=dense,
                   alpha=(1.0 - verdict.confidence) * CONFIRMATION_SHARES[attempt], progress=chunk)
        params = controller if controller is not None else \
            jax.tree.map(lambda x: x[0], problem.pruned(point.coefficients[None]))
        m = measure_margins(problem, [params], seed, verdict)[0]
        v = v.with_margin({"dense": dense_margin, "pruned": m,
                           "kept": margin_kept(m, dense_margin, verdict.margin_tolerance)})
        attempts.append({"attempt": attempt, "stream": v.stream, "sparsity": point.sparsity, "kind": point.kind,
                         "stable": v.stable, "episodes": v.episodes, "gate": v.tests["gate"], "margin": m["kick"]})
        return v

    n = len(candidates.found)
    if tuned is None:
        say(f"screening the best candidates (at most {min(SCREEN, n)})")
        survived = screen(problem, candidates, seed, verdict, progress=say)
    else:
        survived = np.ones(1, bool)
    first = int(np.argmax(survived)) if survived.any() else 0  # the best that survived the screen, else the best
    failed_screen = set(range(first)) if survived.any() else set(range(min(SCREEN, n)))
    order = [first] + [i for i in range(n) if i != first and i not in failed_screen]
    pick = Point(1.0 if first == 0 else None, np.asarray(candidates.coefficients[first], np.float32),
                 float(candidates.sparsity[first]), None, "pick", first)
    confirmation = confirm(pick, tuned)
    points.append(dataclasses.replace(pick, verification=confirmation))
    kept = points[0] if confirmation.stable else None
    if kept is None and tuned is None:
        for i in order[1:1 + FALLBACKS]:
            say(f"verifying candidate {i + 1} ({100 * candidates.sparsity[i]:.1f} %)")
            v = verify(problem, candidates.coefficients[i], seed, verdict, progress=chunk)
            points.append(Point(None, np.asarray(candidates.coefficients[i], np.float32),
                                float(candidates.sparsity[i]), v, "fallback", i))
            if v.accepted("gate"):
                break
        if not any(p.verification.accepted("gate") for p in points[1:]):
            def probe(alpha, i):
                ca = along(problem, c_pick, alpha, rounder)
                say(f"back-off probe {i + 1}: alpha {alpha:.3f} ({100 * s_of(problem, ca):.1f} %)")
                v = verify(problem, ca, seed, verdict, progress=chunk)
                points.append(Point(float(alpha), ca, s_of(problem, ca), v, "probe"))
                return v.accepted("gate"), s_of(problem, ca)

            bisect(probe, s_of(problem, along(problem, c_pick, 1.0, rounder)), resolution)
        passing = sorted((p for p in points[1:] if p.verification.accepted("gate")), key=lambda p: -p.sparsity)
        for point in passing[:MAX_CONFIRMATIONS - 1]:
            v = confirm(point)
            if v.stable:
                kept, confirmation = point, v
                break
    say("boundary curve")
    curve = boundary_curve(problem, c_pick, seed, curve_episodes, verdict, rounder, progress=say) \
        if tuned is None else []
    boundaries = {t: max((p.sparsity for p in points if p.verification.accepted(t)), default=0.0) for t in TESTS}
    screened = 0 if tuned is not None else (first + 1 if survived.any() else min(SCREEN, n))
    tests_made = {"tests": len(points) + len(attempts) - 1, "confirmations": len(attempts), "screened": screened,
                  "curve_points": len(curve)}
    stated = 1.0 - (1.0 - verdict.confidence) * sum(CONFIRMATION_SHARES[:max(1, len(attempts))])
    pairs = sum((non_monotone(points, t) for t in TESTS), [])
    if kept is None:
        return Boundary(np.zeros_like(c_pick), 0.0, "dense", None, None, attempts, points, boundaries, curve, pairs,
                        tests_made, dense_margin, stated)
    return Boundary(kept.coefficients, kept.sparsity, kept.kind, kept.candidate, confirmation, attempts, points,
                    boundaries, curve, pairs, tests_made, dense_margin, stated)
