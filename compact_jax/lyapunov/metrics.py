"""Stability metrics of a closed loop from its Lyapunov trace V_0 … V_T (COM-PACT, Sec. "Performance Evaluation
Function" and Fig. 3: a stable controller makes V decrease to ≈ 0 and stay there).

V is the dense loop's cost to go in absolute units (agent steps of stage cost, ``compact_jax.lyapunov.train``), so
the criterion is in those units too, not relative to V_0 (``StabilityCriteria``):

- the *band* ``V ≤ ρ₁`` is the equilibrium as V sees it: the noise floor of V on a pole balancing upright (pixel
  jitter of the 28×28 frames), within which V is not asked to decrease;
- a *violation* is a step on which V rises by more than ``τ`` while above the band (``max(V_t, V_{t+1}) > ρ₁``), or a
  non-finite V;
- ``max_rise``: the largest climb of V above its running minimum at a step where V is above the band (it also
  catches a creep made of many rises each below ``τ``, and a pole that leaves the band after it entered);
  ``monotone``: ``max_rise ≤ τ``;
- ``settle_step``: the first step from which ``V ≤ ρ₁`` for good (``T + 1`` if never); ``settled``: that holds for
  at least the last ``hold`` steps;
- ``final_v``: ``V_T / v_scale`` and ``sum_increase``: ``Σ max(ΔV_t, 0) / v_scale`` over the steps above the band —
  in units of ``v_scale`` (V of the pole hanging at rest), so the search's objective sees values in [0, ≈ 1];
- ``stable``: finite, monotone, no violation, settled and ``V_T ≤ ρ₀``.

Everything works on the last axis, so a trace ``(T+1,)``, a batch of episodes ``(K, T+1)`` or a population
``(P, K, T+1)`` go through the same pure functions (jit- and vmap-friendly). ``angle_metrics`` gives the physical
truth to read V against (the pendulum within ``tolerance_deg`` of upright), and ``aggregate`` sums up ``K``
episodes (last axis) for a controller. ``calibrate_criteria`` sets ρ₁, ρ₀ and τ from measurements on a calibration
split of the dense loop.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class StabilityCriteria:
    """The verdict's settings, in units of V (see the module docstring).

    ``band`` (ρ₁): V at or below it is "at the equilibrium"; ``final`` (ρ₀): the largest V allowed at the last
    step; ``rise_tol`` (τ): the largest rise of V allowed above the band; ``hold``: the last steps that must all be
    in the band; ``v_scale``: V of the hanging pole, the unit of ``final_v`` and ``sum_increase``. The defaults are
    those calibrated for the shipped V (``calibrate_criteria``); a V checkpoint carries its own in its metadata
    (``compact_jax.lyapunov.io.load_criteria``).
    """

    band: float = 0.5
    final: float = 0.5
    rise_tol: float = 0.5
    hold: int = 20
    v_scale: float = 40.0
    level: float | None = None

    def __post_init__(self):
        if self.level is None:
            object.__setattr__(self, "level", self.band)
        for name in ("band", "final", "v_scale", "rise_tol", "level"):
            x = getattr(self, name)
            if isinstance(x, bool) or not isinstance(x, (int, float, np.floating, np.integer)) or not math.isfinite(x):
                raise ValueError(f"{name} must be a finite number, got {x!r}")
        for name in ("band", "final", "v_scale", "level"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.rise_tol >= 0:
            raise ValueError(f"rise_tol must be >= 0, got {self.rise_tol}")
        if isinstance(self.hold, bool) or not isinstance(self.hold, (int, np.integer)):
            raise ValueError(f"hold must be an integer, got {self.hold!r}")
        if self.final > self.band:
            raise ValueError(f"final ({self.final}) must not exceed band ({self.band})")
        if self.hold < 1:
            raise ValueError(f"hold must be >= 1, got {self.hold}")
        if self.level > self.band:
            raise ValueError(f"level ({self.level}) must not exceed band ({self.band})")

    @classmethod
    def default(cls) -> "StabilityCriteria":
        return cls()

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "StabilityCriteria":
        """Inverse of ``to_dict``; unknown or missing keys raise ``ValueError`` (``level`` may be missing: criteria
        calibrated before it had none, so theirs is the band)."""
        names = {f.name for f in dataclasses.fields(cls)}
        if not isinstance(d, dict) or not names - {"level"} <= set(d) <= names:
            found = sorted(d) if isinstance(d, dict) else type(d).__name__
            raise ValueError(f"not a StabilityCriteria dict: fields {found}, expected {sorted(names)}")
        return cls(**d)


def _suffix_all(mask: jax.Array) -> jax.Array:
    """``out[..., t] = all(mask[..., t:])``."""
    flipped = jnp.flip(mask.astype(jnp.int32), axis=-1)
    return jnp.flip(jax.lax.cummin(flipped, axis=flipped.ndim - 1), axis=-1).astype(bool)


def _first_from_which(mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(first step from which ``mask`` holds until the end or the length if none, whether there is one)."""
    length = mask.shape[-1]
    tail = _suffix_all(mask)
    found = tail[..., -1]
    return jnp.where(found, jnp.argmax(tail, axis=-1), length).astype(jnp.int32), found


def episode_metrics(v: jax.Array, criteria: StabilityCriteria = StabilityCriteria()) -> dict[str, jax.Array]:
    """Per-episode metrics of Lyapunov traces ``v`` of shape ``(..., T+1)`` (see the module docstring)."""
    v = jnp.asarray(v, jnp.float32)
    if v.ndim < 1 or v.shape[-1] < 2:
        raise ValueError(f"a Lyapunov trace needs at least 2 steps on its last axis, got shape {v.shape}")
    c = criteria
    finite = jnp.all(jnp.isfinite(v), axis=-1)
    dv = jnp.diff(v, axis=-1)
    above = jnp.maximum(v[..., 1:], v[..., :-1]) > c.band
    violations = jnp.sum(~(dv <= c.rise_tol) & (above | ~jnp.isfinite(dv)), axis=-1).astype(jnp.int32)
    sum_increase = jnp.sum(jnp.where(above, jnp.maximum(dv, 0.0), 0.0), axis=-1) / c.v_scale
    climb = v - jax.lax.cummin(v, axis=v.ndim - 1)
    max_rise = jnp.max(jnp.where(v > c.band, climb, 0.0), axis=-1)
    monotone = max_rise <= c.rise_tol
    settle_step, in_band_at_end = _first_from_which(v <= c.band)
    settled = in_band_at_end & (settle_step <= v.shape[-1] - c.hold)
    final_v = v[..., -1] / c.v_scale
    stable = finite & monotone & (violations == 0) & settled & (v[..., -1] <= c.final)
    return {
        "violations": violations,
        "sum_increase": sum_increase,
        "max_rise": max_rise,
        "monotone": monotone,
        "settle_step": settle_step,
        "settled": settled,
        "final_v": final_v,
        "v0": v[..., 0],
        "stable": stable,
    }


def angle_metrics(angle: jax.Array, tolerance_deg: float = 8.0) -> dict[str, jax.Array]:
    """Physical truth per episode from hinge angles ``(..., T+1)`` (rad, 0 = upright): ``angle_settle_step`` (first
    step from which the pole stays within ``tolerance_deg`` of upright; ``T + 1`` if never), ``angle_settled`` and
    ``final_angle_deg`` (|angle| at the last step, degrees)."""
    angle = jnp.asarray(angle, jnp.float32)
    step, found = _first_from_which(jnp.abs(angle) < math.radians(tolerance_deg))
    return {
        "angle_settle_step": step,
        "angle_settled": found,
        "final_angle_deg": jnp.degrees(jnp.abs(angle[..., -1])),
    }


def _masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of ``x`` over the last axis where ``mask``; NaN where nothing is selected."""
    n = jnp.sum(mask, axis=-1)
    total = jnp.sum(jnp.where(mask, x, 0), axis=-1)
    return jnp.where(n > 0, total / jnp.maximum(n, 1), jnp.nan)


def aggregate(per_episode: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """Summarise ``K`` episodes (the last axis of every per-episode metric) into one value per controller.

    ``violations`` is the total over the episodes; ``settle_step_mean`` / ``angle_settle_step_mean`` average the
    settled episodes only (NaN if none settled); ``all_stable`` is the search's hard constraint.
    """
    m = per_episode
    settled = m["settled"]
    out = {
        "violations": jnp.sum(m["violations"], axis=-1),
        "sum_increase": jnp.mean(m["sum_increase"], axis=-1),
        "sum_increase_max": jnp.max(m["sum_increase"], axis=-1),
        "max_rise": jnp.max(m["max_rise"], axis=-1),
        "monotone_fraction": jnp.mean(m["monotone"], axis=-1),
        "settled_fraction": jnp.mean(settled, axis=-1),
        "settle_step_mean": _masked_mean(m["settle_step"].astype(jnp.float32), settled),
        "settle_step_max": jnp.max(m["settle_step"], axis=-1),
        "final_v_mean": jnp.mean(m["final_v"], axis=-1),
        "final_v_max": jnp.max(m["final_v"], axis=-1),
        "stable_fraction": jnp.mean(m["stable"], axis=-1),
        "all_stable": jnp.all(m["stable"], axis=-1),
    }
    if "angle_settled" in m:
        out["angle_settled_fraction"] = jnp.mean(m["angle_settled"], axis=-1)
        out["angle_settle_step_mean"] = _masked_mean(m["angle_settle_step"].astype(jnp.float32), m["angle_settled"])
        out["final_angle_deg_max"] = jnp.max(m["final_angle_deg"], axis=-1)
    if "return" in m:
        out["return_mean"] = jnp.mean(m["return"], axis=-1)
    return out


def stability_metrics(
    v: jax.Array,
    angle: jax.Array | None = None,
    reward: jax.Array | None = None,
    criteria: StabilityCriteria = StabilityCriteria(),
    tolerance_deg: float = 8.0,
) -> dict[str, dict[str, jax.Array]]:
    """``{"per_episode": ..., "aggregate": ...}`` for traces ``v`` of shape ``(..., K, T+1)``.

    ``angle`` (same shape as ``v``) adds the angle-based truth; ``reward`` ``(..., K, T)`` adds each episode's
    ``return``. Pure and jittable (``criteria`` and ``tolerance_deg`` are static Python values).
    """
    per_episode = episode_metrics(v, criteria)
    if angle is not None:
        if jnp.shape(angle) != jnp.shape(v):
            raise ValueError(f"angle must have the shape of v {jnp.shape(v)}, got {jnp.shape(angle)}")
        per_episode.update(angle_metrics(angle, tolerance_deg))
    if reward is not None:
        per_episode["return"] = jnp.sum(jnp.asarray(reward, jnp.float32), axis=-1)
    return {"per_episode": per_episode, "aggregate": aggregate(per_episode)}


def controller_entry(metrics: dict[str, Any], i: int) -> dict[str, Any]:
    """Controller ``i``'s values of population metrics (leading axis P), JSON-ready (``to_python``)."""
    return to_python({k: v[i] for k, v in metrics.items()})


def to_python(tree: Any) -> Any:
    """Arrays of a metrics tree as JSON-ready Python values (lists, ints, floats, bools; NaN/inf → None)."""

    def convert(x):
        a = np.asarray(x)
        if a.dtype == bool:
            return a.tolist()
        if np.issubdtype(a.dtype, np.integer):
            return a.astype(int).tolist()
        a = a.astype(float)
        if a.ndim == 0:
            return float(a) if np.isfinite(a) else None
        return [convert(e) for e in a]

    return jax.tree.map(convert, tree)


# -- calibration and validation of the verdict (numpy, host side) -------------------------------------------------
def calibrate_criteria(v: np.ndarray, angle: np.ndarray, v_still: np.ndarray, v_hanging: float, hold: int = 20,
                       tolerance_deg: float = 8.0, balance_after: int = 5, quantile: float = 1.0,
                       level_window: int | None = None) -> tuple[StabilityCriteria, dict]:
    """``StabilityCriteria`` from a calibration split of the dense loop: V traces ``v`` and hinge angles ``angle``
    ``(N, T+1)`` of ``N`` task episodes (not used to train V), and ``v_still``: V of the pole held still at angles
    across the balancing dead zone (the pixel jitter at the top, without the loop's motion).

    - noise floor, ``band = final``: the ``quantile`` (over episodes) of the largest V on a balancing pole, i.e. of
      each calibration episode's states from ``balance_after`` steps after it settled by angle (within
      ``tolerance_deg`` for good), and at least the largest V of ``v_still``;
    - ``rise_tol``: the ``quantile`` of ``max_rise`` (climb of V above the band) over the calibration episodes that
      settle;
    - ``level`` (with ``level_window``, the verdict's hold: the traces' last ``level_window`` steps): the
      ``quantile`` of the mean V over those steps, over the episodes that settle (at most the band); without it the
      band.

    A quantile, not the maximum: the maximum of ``N`` episodes is one outlier (τ = 6.47 let setbacks of 14 % of
    V(hanging) pass); at ``quantile`` q each criterion rejects a fresh dense episode with probability about 1 − q
    (conformally, at most ``(N − ⌈q(N + 1)⌉ + 1)/(N + 1)``: ``info["false_rejection_bound"]``), a stated
    false-rejection rate. ``quantile = 1`` is the maximum. Returns the criteria and what was measured.
    """
    if not 0.5 <= quantile <= 1.0:
        raise ValueError(f"quantile must be in [0.5, 1], got {quantile}")
    v, angle = np.asarray(v, np.float64), np.asarray(angle, np.float64)
    if v.ndim != 2 or v.shape != angle.shape or v.shape[0] < 1:
        raise ValueError(f"need v and angle of one shape (N, T+1), got {v.shape} and {angle.shape}")
    truth = {k: np.asarray(x) for k, x in angle_metrics(angle, tolerance_deg).items()}
    settled = truth["angle_settled"]
    if not settled.any():
        raise ValueError("no calibration episode settles by angle: the dense loop is not stable, nothing to calibrate")
    t = np.arange(v.shape[1])[None]
    balancing = settled[:, None] & (t >= truth["angle_settle_step"][:, None] + balance_after)
    per_episode_floor = np.where(balancing, v, -np.inf).max(axis=1)[settled]
    band = float(max(upper_quantile(per_episode_floor, quantile), np.max(v_still)))
    probe = StabilityCriteria(band=band, final=band, rise_tol=0.0, hold=hold, v_scale=float(v_hanging))
    max_rise = np.asarray(episode_metrics(v[settled].astype(np.float32), probe)["max_rise"])
    held_mean = v[settled][:, -level_window:].mean(axis=1) if level_window else np.asarray([band])
    level = min(band, upper_quantile(held_mean, quantile))
    criteria = StabilityCriteria(band=band, final=band, rise_tol=upper_quantile(max_rise, quantile), hold=hold,
                                 v_scale=float(v_hanging), level=level)
    n = int(settled.sum())
    rank = min(n, math.ceil(quantile * (n + 1)))
    info = {
        "episodes": int(v.shape[0]),
        "settled_episodes": n,
        "quantile": quantile,
        "false_rejection_bound": (n - rank + 1) / (n + 1),
        "band_false_rejections": int(np.sum(per_episode_floor > band)),
        "rise_false_rejections": int(np.sum(max_rise > criteria.rise_tol)),
        "level_false_rejections": int(np.sum(held_mean > criteria.level)),
        "held_mean_v_quantiles": dict(zip(("50", "90", "99", "max"),
                                          np.percentile(held_mean, [50, 90, 99, 100]).round(5).tolist())),
        "balancing_v_quantiles": dict(zip(("50", "90", "99", "max"),
                                          np.percentile(per_episode_floor, [50, 90, 99, 100]).round(4).tolist())),
        "still_pole_v_max": float(np.max(v_still)),
        "max_rise_quantiles": dict(zip(("50", "90", "99", "max"),
                                       np.percentile(max_rise, [50, 90, 99, 100]).round(4).tolist())),
    }
    return criteria, info


def upper_quantile(x: np.ndarray, q: float) -> float:
    """The conformal upper quantile: the ``⌈q (N + 1)⌉``-th smallest of ``N`` values (the largest if beyond)."""
    x = np.sort(np.asarray(x, np.float64).ravel())
    return float(x[min(x.size, math.ceil(q * (x.size + 1))) - 1])


def steps_to_settle(angle: np.ndarray, tolerance_deg: float = 8.0) -> tuple[np.ndarray, np.ndarray]:
    """``(remaining, settled)``: per state of hinge-angle traces ``(N, T+1)``, the agent steps until the pole is within
    ``tolerance_deg`` of upright for good (0 from then on; ``angle_metrics``), and which episodes settle at all."""
    truth = {k: np.asarray(x) for k, x in angle_metrics(angle, tolerance_deg).items()}
    t = np.arange(np.shape(angle)[-1])
    return np.maximum(truth["angle_settle_step"][..., None] - t, 0), truth["angle_settled"]


def spearman_v_vs_steps_to_settle(v: np.ndarray, angle: np.ndarray, tolerance_deg: float = 8.0) -> float | None:
    """Spearman's rank correlation between V and the steps remaining to settle, pooled over the approach states
    (up to and including the settle step) of the settled episodes of ``(N, T+1)`` traces; ``None`` if fewer than 3."""
    from scipy.stats import spearmanr

    remaining, settled = steps_to_settle(angle, tolerance_deg)
    t = np.arange(np.shape(angle)[-1])[None]
    approach = settled[:, None] & (t <= remaining[:, :1])  # remaining[:, 0] is the settle step
    x, y = np.asarray(v)[approach], remaining[approach]
    if x.size < 3 or np.all(y == y[0]) or np.all(x == x[0]):
        return None
    return float(spearmanr(x, y)[0])


def accepting_set_tightness(v: np.ndarray, angle: np.ndarray, velocity: np.ndarray, criteria: StabilityCriteria,
                            max_angle_deg: float = 12.0, max_velocity: float = 1.5) -> dict[str, Any]:
    """How tight V's accepting set is on states ``v``, ``angle``, ``velocity`` (any equal shapes): of the states with
    V in the band (``V ≤ criteria.band``), the fraction with the pole within ``max_angle_deg`` and ``max_velocity``
    of upright at rest, and the worst of them."""
    v, angle, velocity = (np.asarray(x, np.float64).ravel() for x in (v, angle, velocity))
    accepted = v <= criteria.band
    deg, speed = np.degrees(np.abs(angle[accepted])), np.abs(velocity[accepted])
    inside = (deg <= max_angle_deg) & (speed <= max_velocity)
    return {
        "states": int(v.size),
        "accepted_states": int(accepted.sum()),
        "neighbourhood": {"angle_deg": max_angle_deg, "velocity": max_velocity},
        "inside_fraction": float(inside.mean()) if accepted.any() else None,
        "outside_states": int((~inside).sum()),
        "accepted_max_angle_deg": float(deg.max()) if accepted.any() else None,
        "accepted_max_velocity": float(speed.max()) if accepted.any() else None,
    }
