"""Stability metrics of a closed loop from its Lyapunov trace V_0 … V_T (COM-PACT, Sec. "Performance Evaluation
Function" and Fig. 3: a stable controller makes V decrease monotonically to ≈ 0 and stay there).

Everything is normalised by the episode's reference value ``V_ref = max(V_0, v0_floor)`` and works on the last axis,
so a trace of shape ``(T+1,)``, a batch of episodes ``(K, T+1)`` or a population ``(P, K, T+1)`` go through the same
pure functions (jit- and vmap-friendly). Per episode (``episode_metrics``):

- ``violations``: steps with ``ΔV / V_ref > tol`` (a NaN step counts as a violation);
- ``sum_increase``: ``Σ_t max(ΔV_t, 0) / V_ref``, every increase however small;
- ``max_rise``: the largest rise of V above its running minimum, ``max_t (V_t − min_{s≤t} V_s) / V_ref``; it also
  catches an oscillation made of many increases each below ``tol``;
- ``monotone``: ``max_rise ≤ tol`` (V never climbs back by more than the tolerance);
- ``settle_step``: the first step from which ``V / V_ref < settle_frac`` for good; ``T + 1`` if it never settles,
  with ``settled`` telling which;
- ``final_v``: ``V_T / V_ref``;
- ``stable``: monotone, no violation, settled, ``final_v < final_frac`` and finite throughout.

``angle_metrics`` gives the physical truth to read V against (the pendulum within ``tolerance_deg`` of upright), and
``aggregate`` sums up ``K`` episodes (last axis) for a controller.

``v0_floor`` keeps episodes that start almost upright (V_0 ≈ 0) from being judged against a vanishing scale; it is
in units of V, which ``compact_jax.lyapunov.train`` calibrates so that a typical start has V = 1 (a start at −1°
with the trained agent balancing after it reads V ≈ 0.003 while the pole jitters by ±2°).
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
    """Tolerances of the stability metrics (all relative to ``V_ref = max(V_0, v0_floor)``).

    ``tol`` = 5 % sits above the noise floor of a V learned from 28×28 pixels (≈ 6° per pixel at the bob): on
    held-out episodes of a converging controller the largest rise of such a V was 1.7 % of V_0 in the median
    episode and 3 % at the 90th percentile, while a non-monotone approach or an oscillation rises by tens of %.
    """

    tol: float = 0.05
    settle_frac: float = 0.01
    final_frac: float = 0.01
    v0_floor: float = 0.2

    def __post_init__(self):
        for name in ("tol", "settle_frac", "final_frac"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.v0_floor >= 0:
            raise ValueError(f"v0_floor must be >= 0, got {self.v0_floor}")

    @classmethod
    def default(cls) -> "StabilityCriteria":
        return cls()

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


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
    v0 = v[..., 0]
    ratio = v / jnp.maximum(v0, criteria.v0_floor)[..., None]
    dv = jnp.diff(ratio, axis=-1)
    violations = jnp.sum(~(dv <= criteria.tol), axis=-1).astype(jnp.int32)
    sum_increase = jnp.sum(jnp.maximum(dv, 0.0), axis=-1)
    max_rise = jnp.max(ratio - jax.lax.cummin(ratio, axis=ratio.ndim - 1), axis=-1)
    monotone = max_rise <= criteria.tol
    settle_step, settled = _first_from_which(ratio < criteria.settle_frac)
    final_v = ratio[..., -1]
    finite = jnp.all(jnp.isfinite(v), axis=-1)
    stable = monotone & (violations == 0) & settled & (final_v < criteria.final_frac) & finite
    return {
        "violations": violations,
        "sum_increase": sum_increase,
        "max_rise": max_rise,
        "monotone": monotone,
        "settle_step": settle_step,
        "settled": settled,
        "final_v": final_v,
        "v0": v0,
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
