"""A boundary that backs off instead of failing, and the curve around it (COM-PACT, Sec. "Experiments", Table 3
along the found direction).

The pick of a search sits at the edge, where a few lucky episodes decide. When its verification fails,
``back_off`` bisects along the segment from the dense loop to the pick — coefficients ``α·c``, ``α ∈ [0, 1]``, each
probe verified on fresh starts of its own stream (``select.verify``, stopping early once it cannot pass) — to the
largest ``α`` that passes, to a resolution in sparsity (1 % of TOLD by default). ``α = 0`` is the dense loop, stable
by definition wherever it is certified, so the answer is never empty while the dense loop passes.

``boundary_curve`` measures the same direction on a grid of ``α`` (fewer episodes each, rates with their intervals):
where it holds, where it degrades, where it breaks. ``measure_margins`` gives each controller's disturbance margin
(``verdict.margin``).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from compact_jax.lyapunov.closed_loop import population_kicked_v, verdict_starts
from compact_jax.lyapunov.verdict import VerdictConfig, margin, margin_kicks
from compact_jax.pruning import sparsity
from compact_jax.search.cache import cached
from compact_jax.search.problem import Problem, episode_keys
from compact_jax.search.select import Verification, finite_params, verify

CURVE_STREAM = 20  # grid point i: stream 20 + i
BACKOFF_STREAM = 40  # probe i: stream 40 + i
MARGIN_STREAM = 60
CURVE_ALPHAS = (0.25, 0.5, 0.75, 1.25)

Rounder = Callable[[np.ndarray], np.ndarray]  # coefficients -> deployable coefficients (e.g. rounded widths)


@dataclasses.dataclass(frozen=True)
class CurvePoint:
    """One controller on the segment: ``alpha``, its coefficients and sparsity, its verification; ``probe``: made by
    the back-off (else a grid point or the pick)."""

    alpha: float
    coefficients: np.ndarray
    sparsity: float
    verification: Verification
    kind: str

    def to_dict(self) -> dict[str, Any]:
        v = self.verification
        return {"alpha": self.alpha, "sparsity": self.sparsity, "kind": self.kind, "episodes": v.episodes,
                "certified_rate": v.pruned_stable_on_certified, "certified_interval": v.certified_on["interval"],
                "settled_rate": v.pruned["settled_fraction"], "return_mean": v.pruned["return_mean"],
                "dense_return_mean": v.dense["return_mean"], "stable": v.stable, "stopped_early": v.stopped_early,
                "margin": None if v.margin is None else v.margin["pruned"]}


def along(problem: Problem, c, alpha: float, rounder: Rounder | None = None) -> np.ndarray:
    """``α·c`` (clipped to the search space's largest coefficient on the searched groups), made deployable."""
    c = np.asarray(c, np.float32)
    scaled = np.clip(alpha * c, 0.0, np.maximum(c, problem.space.max_coefficient)).astype(np.float32)
    return scaled if rounder is None else np.asarray(rounder(scaled), np.float32)


def measure_margins(problem: Problem, cs, seed: int, verdict: VerdictConfig, controllers=None) -> list[dict]:
    """The disturbance margin of the dense controller (first) and of each controller pruned with ``cs`` (or given as
    ``controllers`` at the dense shapes with a leading axis)."""
    pruned = problem.pruned(np.stack([np.asarray(c, np.float32) for c in cs])) if controllers is None else controllers
    both = jax.tree.map(lambda d, p: jnp.concatenate([d[None], p]), problem.params, pruned)
    kicks = jnp.asarray(margin_kicks(verdict))
    s = problem.setup
    task = s.env.episode_length
    starts, _, keys = verdict_starts(episode_keys(seed, MARGIN_STREAM, int(kicks.shape[0])), verdict.kick)
    kick = verdict.kick_step(task)
    tr = cached(problem.trace_cache, problem.batch_key("margin", both, starts, kicks, keys, verdict.to_dict()),
                lambda: {"angle": population_kicked_v(problem.params, both, problem.v_variables, starts,
                                                      jnp.full(kicks.shape, kick, jnp.int32), kicks, keys, env=s.env,
                                                      cfg=s.cfg, lyap_cfg=s.lyap_cfg, controller=s.controller,
                                                      length=verdict.length(task)).angle})
    angle, ok = tr["angle"][..., kick:], finite_params(both)
    return [margin(np.asarray(kicks), angle[i], s.criteria.hold, ok[i]) for i in range(angle.shape[0])]


def _point(problem, c, alpha, kind, seed, episodes, verdict, stream, early_stop=True) -> CurvePoint:
    v = verify(problem, c, seed, episodes, verdict=verdict, stream=stream, early_stop=early_stop)
    return CurvePoint(float(alpha), np.asarray(c, np.float32),
                      float(sparsity(problem.groups, problem.params, jnp.asarray(c))), v, kind)


def bisect(probe: Callable[[float, int], tuple[bool, float]], s_fail: float, resolution: float,
           max_probes: int = 12) -> tuple[float, list[tuple[float, bool, float]]]:
    """The largest ``α ∈ [0, 1]`` found to pass, by bisection between ``α = 0`` (passes, sparsity 0) and ``α = 1``
    (failed, sparsity ``s_fail``) until the passing and failing ends' sparsities differ by at most ``resolution``.
    ``probe(α, i) -> (passes, sparsity)`` judges the ``i``-th probe. Returns it and every probe ``(α, passes, s)``."""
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


def back_off(problem: Problem, c, seed: int, episodes: int, verdict: VerdictConfig, rounder: Rounder | None = None,
             resolution: float = 0.01, max_probes: int = 12) -> tuple[CurvePoint | None, list[CurvePoint]]:
    """``bisect`` along ``α·c``, each probe verified on fresh starts of its own stream (``BACKOFF_STREAM + i``);
    returns the largest passing probe (``None``: none passed, the dense loop is the answer) and every probe."""
    points: list[CurvePoint] = []

    def probe(alpha, i):
        point = _point(problem, along(problem, c, alpha, rounder), alpha, "probe", seed, episodes, verdict,
                       BACKOFF_STREAM + i)
        points.append(point)
        return point.verification.stable, point.sparsity

    s_fail = float(sparsity(problem.groups, problem.params, jnp.asarray(along(problem, c, 1.0, rounder))))
    best_alpha, _ = bisect(probe, s_fail, resolution, max_probes)
    best = next((p for p in points if p.alpha == best_alpha and p.verification.stable), None)
    return best, points


def boundary_curve(problem: Problem, c, seed: int, episodes: int, verdict: VerdictConfig,
                   rounder: Rounder | None = None, alphas=CURVE_ALPHAS) -> list[CurvePoint]:
    """The grid points ``α ∈ alphas`` of the segment from the dense loop to ``c``, each on ``episodes`` fresh starts
    of its own stream (all of them: rates, not a pass/fail)."""
    return [_point(problem, along(problem, c, a, rounder), a, "grid", seed, episodes, verdict, CURVE_STREAM + i,
                   early_stop=False) for i, a in enumerate(alphas)]


def with_margins(problem: Problem, points: list[CurvePoint], seed: int, verdict: VerdictConfig
                 ) -> tuple[dict, list[CurvePoint]]:
    """Every point's verification with its margin (one batched measurement); returns the dense margin too."""
    if not points:
        return measure_margins(problem, [np.zeros(len(problem.groups), np.float32)], seed, verdict)[0], points
    margins = measure_margins(problem, [p.coefficients for p in points], seed, verdict)
    dense = margins[0]
    out = [dataclasses.replace(p, verification=p.verification.with_margin({"dense": dense, "pruned": m}))
           for p, m in zip(points, margins[1:])]
    return dense, out
