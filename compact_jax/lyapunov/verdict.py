"""The stability verdict a control engineer can sign: horizon-free, perturbation-tested, with a stated confidence.

A verdict episode is longer than the task's (COM-PACT's Sec. "Performance Evaluation Function" judges the 125 task
steps only, which cannot see a loop that settles and then slowly diverges):

1. **task** (``T`` = 125 agent steps) from the task's random start: the swing-up; its reward is the return;
2. **hold** (``hold_steps``): the loop goes on; V must have entered the band by the end of the task and stay in it
   for the whole hold, with no climb above the rise tolerance on the way (``metrics.episode_metrics`` over steps
   0 … T + hold, ``hold = hold_steps``) and ``V ≤ ρ₀`` at its end;
3. **kick** (``recover_steps``): at step ``T + hold`` the angular velocity jumps by ``±kick`` rad/s (a push while
   balancing); the loop must bring V back into the band for the last ``criteria.hold`` steps, and the physical loop
   must *contract*: the largest |θ| over those last steps is at most ``max_contraction`` times the largest |θ| over
   the ``contraction_window`` steps after the kick. The default 1 rad/s is more than the shipped pixel policy absorbs
   in place (its margin is 0.4 rad/s): it usually falls and swings up again, so this phase tests that the loop
   *returns* and settles again. Slow divergence is caught by the hold and the return together: ``unstable:1.01``
   (growth 1.01 per step at upright; from a quiet start it can hold the band for 50–600 steps) leaves V's band
   during the hold in 81 % of episodes and never returns after the push (contraction ≥ 0.95, the dense loop 0.011–
   0.024). A push inside the balancing basin (≤ the margin) would measure the local growth rate directly; that is
   the margin's job (below), not the verdict's.

   A least-squares ARX fit of the true state near upright over the recovery (``local_spectral_radius``) is reported
   beside it, not judged: on the pixel loop at rest it is fitted to quantisation noise (radius > 1 on 4 % of dense
   episodes that recovered to 2 % of the push).

An episode is *certified* when all three hold and the controller's parameters and actions are finite and its task
return is > 0 (a loop that earns nothing is no controller). The physical truth (``settled``) asks the same of the
hinge angle: within 8° of upright from some step ≤ T through the whole hold, and again for the last
``criteria.hold`` steps after the kick.

A fraction over ``n`` episodes is an estimate: ``clopper_pearson`` gives its exact two-sided 95 % interval (and
``same_rate_p`` Fisher's exact test of two such fractions), and a
controller is called **stable** only where the one-sided 95 % lower bound of its certified rate, on the starts where
the dense loop is certified, is ≥ ``1 − risk`` (``stable_at_risk``); with no failure that needs
``episodes_for_risk(risk)`` episodes (59 at risk 0.05; 100/100 states "≥ 97.0 % at 95 % confidence").

The **disturbance margin** (``margin``): verdict episodes (the loop swings up and holds, as in the task) whose push
at step ``T + hold`` has the sizes ``margin_kicks`` (both signs, ``margin_starts`` starts each); the margin is the
largest kick from which every smaller or equal kick recovered (after the push, the pole back within 8° for the last
``criteria.hold`` steps and never beyond 90°: not knocked over). Started from a still pole at the top instead, the
pixel policy does not balance (three identical frames are not a state it has seen) and every "recovery" was a new
swing-up. A pruned loop that is nominally stable but lost its margin is
what breaks on hardware.

Host-side numpy on traces (``closed_loop.verdict_closed_loop``, ``closed_loop.margin_closed_loop`` make them).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from compact_jax.lyapunov.metrics import StabilityCriteria, episode_metrics
from compact_jax.presets import preset

UPRIGHT_DEG = 8.0  # the task's upright band (dm_control's), the physical truth's tolerance
# The parts of ``episode_verdict``'s certificate, each of which must hold (what a rejection reports as failed).
VERDICT_PARTS = ("finite", "earns", "v_held", "v_recovered", "contracts")


@dataclasses.dataclass(frozen=True)
class VerdictConfig:
    """Settings of the verdict (module docstring). Steps are agent steps (0.16 s each)."""

    hold_steps: int = 100
    kick: float = 1.0
    recover_steps: int = 75
    contraction_window: int = 25
    max_contraction: float = 0.5
    local_lag: int = 3
    local_max_angle_deg: float = 30.0
    local_min_samples: int = 20
    risk: float = 0.05
    confidence: float = 0.95
    margin_kicks: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0, 1.5, 2.0)
    margin_starts: int = 2

    def __post_init__(self):
        for name in ("hold_steps", "recover_steps", "contraction_window", "local_lag", "local_min_samples",
                     "margin_starts"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not (math.isfinite(self.kick) and self.kick > 0):
            raise ValueError(f"kick must be finite and > 0, got {self.kick}")
        if not 0 < self.risk < 1 or not 0 < self.confidence < 1:
            raise ValueError(f"risk and confidence must be in (0, 1), got {self.risk}, {self.confidence}")
        if not self.margin_kicks or any(not (math.isfinite(k) and k > 0) for k in self.margin_kicks) \
                or list(self.margin_kicks) != sorted(self.margin_kicks):
            raise ValueError(f"margin_kicks must be increasing finite kicks > 0, got {self.margin_kicks}")
        if not 0 < self.max_contraction < 1 or not math.isfinite(self.local_max_angle_deg):
            raise ValueError(f"max_contraction must be in (0, 1), got {self.max_contraction}")
        if self.contraction_window + 20 > self.recover_steps:
            raise ValueError(f"recover_steps ({self.recover_steps}) must exceed contraction_window + 20")

    @preset
    def default(cls) -> "VerdictConfig":
        return cls()

    @preset
    def tiny(cls) -> "VerdictConfig":
        """For tests: short phases, two margin kicks."""
        return cls(hold_steps=10, recover_steps=30, contraction_window=8, local_min_samples=8, margin_kicks=(0.5, 2.0),
                   margin_starts=1)

    def replace(self, **changes) -> "VerdictConfig":
        return dataclasses.replace(self, **changes)

    def length(self, task_steps: int) -> int:
        """Agent steps of one verdict episode."""
        return task_steps + self.hold_steps + self.recover_steps

    def kick_step(self, task_steps: int) -> int:
        return task_steps + self.hold_steps

    def settle_by(self, task_steps: int) -> int:
        """The latest step from which V may stay in the band for the hold phase to pass (``episode_verdict``'s
        ``v_held``: its ``kick_step + 1`` states must end with ``hold_steps`` in the band)."""
        return self.kick_step(task_steps) + 1 - self.hold_steps

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["margin_kicks"] = list(self.margin_kicks)
        return d


# -- confidence ---------------------------------------------------------------------------------------------------
def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper–Pearson) two-sided interval of a binomial rate from ``k`` successes in ``n`` trials; ``(0, 1)``
    for ``n = 0``."""
    from scipy.stats import beta

    k, n = int(k), int(n)
    if n < 0 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return 0.0, 1.0
    a = 1.0 - confidence
    low = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    high = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return low, high


def lower_bound(k: int, n: int, confidence: float = 0.95) -> float:
    """One-sided Clopper–Pearson lower bound: the rate is ≥ it with ``confidence`` (``0.05^(1/n)`` for ``k = n``
    at 95 %: 20/20 → 86.1 %, 59/59 → 95.0 %, 100/100 → 97.0 %)."""
    return clopper_pearson(k, n, 1.0 - 2.0 * (1.0 - confidence))[0]


def stable_at_risk(k: int, n: int, risk: float, confidence: float = 0.95) -> bool:
    """Stable: the one-sided lower bound (``lower_bound``) of the certified rate ``k / n`` clears ``1 − risk``."""
    return n > 0 and lower_bound(k, n, confidence) >= 1.0 - risk


def same_rate_p(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided p-value of Fisher's exact test that ``k1`` of ``n1`` and ``k2`` of ``n2`` come from one rate (1.0
    where either ``n`` is 0): a small value says the two rates differ."""
    from scipy.stats import fisher_exact

    k1, n1, k2, n2 = int(k1), int(n1), int(k2), int(n2)
    if min(n1, n2) < 0 or not (0 <= k1 <= n1 and 0 <= k2 <= n2):
        raise ValueError(f"need 0 <= k <= n, got {k1}/{n1} and {k2}/{n2}")
    if n1 == 0 or n2 == 0:
        return 1.0
    return float(fisher_exact([[k1, n1 - k1], [k2, n2 - k2]]).pvalue)


def episodes_for_risk(risk: float, confidence: float = 0.95) -> int:
    """Fewest episodes whose clean run (no failure) clears ``1 − risk`` (59 at risk 0.05, 95 %)."""
    n = 1
    while not stable_at_risk(n, n, risk, confidence):
        n += 1
    return n


def rate(k: int, n: int, confidence: float = 0.95) -> dict[str, Any]:
    """``{"k", "n", "rate", "interval", "lower_bound"}`` of ``k`` of ``n``: the two-sided 95 % interval and the
    one-sided 95 % lower bound the verdict reads (rate ``None`` for ``n = 0``)."""
    return {"k": int(k), "n": int(n), "rate": (k / n) if n else None,
            "interval": list(clopper_pearson(k, n, confidence)), "lower_bound": lower_bound(k, n, confidence)}


# -- the identified local model -----------------------------------------------------------------------------------
def local_spectral_radius(angle: np.ndarray, velocity: np.ndarray, lag: int = 2, max_angle_deg: float = 30.0,
                          min_samples: int = 20, ridge: float = 1e-6) -> np.ndarray:
    """Per trace ``(..., L)`` of the true state, the spectral radius of the ARX model fitted by least squares to the
    transitions whose states (the current one, its ``lag - 1`` predecessors and the next) are all within
    ``max_angle_deg`` of upright; ``inf`` where fewer than ``min_samples`` such transitions exist (no evidence of
    contraction) or a state is non-finite."""
    angle, velocity = np.asarray(angle, np.float64), np.asarray(velocity, np.float64)
    shape = angle.shape[:-1]
    a2, v2 = angle.reshape(-1, angle.shape[-1]), velocity.reshape(-1, velocity.shape[-1])
    out = np.full(a2.shape[0], np.inf)
    near_limit = math.radians(max_angle_deg)
    for i in range(a2.shape[0]):
        x = np.stack([a2[i], v2[i]], axis=-1)  # (L, 2)
        if not np.all(np.isfinite(x)):
            continue
        near = np.abs(a2[i]) <= near_limit
        length = x.shape[0]
        rows = [t for t in range(lag - 1, length - 1) if near[t - lag + 1:t + 2].all()]
        if len(rows) < min_samples:
            continue
        rows = np.asarray(rows)
        regressors = np.concatenate([x[rows - j] for j in range(lag)] + [np.ones((rows.size, 1))], axis=1)
        target = x[rows + 1]
        scale = np.maximum(np.abs(regressors).max(axis=0), 1e-12)
        r = regressors / scale
        gram = r.T @ r + ridge * rows.size * np.eye(r.shape[1])
        coef = np.linalg.solve(gram, r.T @ target) / scale[:, None]  # (2·lag + 1, 2)
        blocks = coef[:-1].T  # (2, 2·lag): [A_1 | A_2 | ...]
        companion = np.zeros((2 * lag, 2 * lag))
        companion[:2] = blocks
        companion[2:, :-2] = np.eye(2 * (lag - 1))
        out[i] = float(np.max(np.abs(np.linalg.eigvals(companion))))
    return out.reshape(shape)


# -- per-episode verdict ------------------------------------------------------------------------------------------
def episode_verdict(v, angle, velocity, reward, invalid, criteria: StabilityCriteria, config: VerdictConfig,
                    task_steps: int, finite_params=True) -> dict[str, np.ndarray]:
    """Per-episode verdict of verdict traces: ``v``, ``angle``, ``velocity`` ``(..., L+1)`` and ``reward``,
    ``invalid`` (the env refused a non-finite action) ``(..., L)``, ``L = config.length(task_steps)``;
    ``finite_params``: per controller (broadcast over the episode axis, the last of the leading ones).

    Returns numpy arrays ``(...)``: ``certified`` (the verdict), ``settled`` (the physical truth), and their parts
    (``v_held``, ``v_recovered``, ``contracts``, ``contraction``, ``angle_held``, ``angle_recovered``, ``earns``,
    ``finite``, ``return``, ``max_rise``, ``violations``, ``settle_step``; ``local_radius``, reported only)."""
    v, angle, velocity = (np.asarray(a, np.float32) for a in (v, angle, velocity))
    reward, invalid = np.asarray(reward, np.float32), np.asarray(invalid)
    length = config.length(task_steps)
    if v.shape[-1] != length + 1 or reward.shape[-1] != length:
        raise ValueError(f"verdict traces need {length + 1} states and {length} rewards, got {v.shape[-1]} and "
                         f"{reward.shape[-1]}")
    kick = config.kick_step(task_steps)
    held = {k: np.asarray(x) for k, x in
            episode_metrics(v[..., :kick + 1], dataclasses.replace(criteria, hold=config.hold_steps)).items()}
    v_recovered = np.all(v[..., -criteria.hold:] <= criteria.band, axis=-1)
    up = np.abs(angle) < math.radians(UPRIGHT_DEG)
    angle_held = _held_from(up[..., :kick + 1], task_steps)
    angle_recovered = np.all(up[..., -criteria.hold:], axis=-1)
    radius = local_spectral_radius(angle[..., kick + 1:], velocity[..., kick + 1:], config.local_lag,
                                   config.local_max_angle_deg, config.local_min_samples)
    pushed = np.abs(angle[..., kick + 1:kick + 1 + config.contraction_window]).max(axis=-1)
    left = np.abs(angle[..., -criteria.hold:]).max(axis=-1)
    contraction = left / np.maximum(pushed, math.radians(1.0))
    contracts = np.nan_to_num(contraction, nan=np.inf) <= config.max_contraction
    finite = (np.all(np.isfinite(v), axis=-1) & np.all(np.isfinite(angle), axis=-1) & ~np.any(invalid, axis=-1)
              & np.broadcast_to(np.asarray(finite_params, bool)[..., None], v.shape[:-1]))
    task_return = reward[..., :task_steps].sum(axis=-1)
    earns = task_return > 0
    certified = finite & earns & held["stable"].astype(bool) & v_recovered & contracts
    return {
        "certified": certified,
        "settled": angle_held & angle_recovered,
        "v_held": held["stable"].astype(bool),
        "v_recovered": v_recovered,
        "contracts": contracts,
        "contraction": contraction,
        "angle_held": angle_held,
        "angle_recovered": angle_recovered,
        "local_radius": radius,
        "earns": earns,
        "finite": finite,
        "return": task_return,
        "max_rise": held["max_rise"],
        "violations": held["violations"],
        "settle_step": held["settle_step"],
    }


def _held_from(mask: np.ndarray, by: int) -> np.ndarray:
    """``mask`` holds from some step ``≤ by`` through the last step."""
    tail = np.flip(np.cumprod(np.flip(mask, -1), axis=-1), -1).astype(bool)  # tail[t] = all(mask[t:])
    return tail[..., : by + 1].any(axis=-1)


def summary(per_episode: dict[str, np.ndarray], confidence: float = 0.95, on: np.ndarray | None = None
            ) -> dict[str, Any]:
    """One controller's episodes (1-D arrays): counts, rates and their intervals; ``on`` restricts the certified
    rate to those episodes (the starts where the dense loop is certified), reported as ``certified_on``."""
    m = per_episode
    n = int(np.size(m["certified"]))
    out = {
        "episodes": n,
        "certified": rate(int(np.sum(m["certified"])), n, confidence),
        "settled": rate(int(np.sum(m["settled"])), n, confidence),
        "return_mean": float(np.mean(m["return"])) if n else None,
        "local_radius_median": _finite_median(m["local_radius"]),
        "failed_parts": {k: int(np.sum(~np.asarray(m[k], bool))) for k in VERDICT_PARTS},
    }
    if on is not None:
        on = np.asarray(on, bool)
        out["certified_on"] = rate(int(np.sum(np.asarray(m["certified"], bool) & on)), int(on.sum()), confidence)
    return out


def _finite_median(x) -> float | None:
    x = np.asarray(x, np.float64).ravel()
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else None


# -- the disturbance margin ---------------------------------------------------------------------------------------
def margin_kicks(config: VerdictConfig) -> np.ndarray:
    """The signed kick of each margin episode: every kick, both signs, ``margin_starts`` times: ``(n,)``."""
    k = np.asarray(config.margin_kicks, np.float32)
    return np.tile(np.concatenate([k, -k]), config.margin_starts)


def margin(kicks: np.ndarray, angle: np.ndarray, criteria_hold: int, finite=True, fall_deg: float = 90.0
           ) -> dict[str, Any]:
    """The largest kick from which this and every smaller kick recovered (``0.0`` if the smallest failed), from
    margin traces ``angle`` ``(n, L+1)`` of the signed ``kicks`` ``(n,)``; plus the recovered fraction per size.
    Recovered: back within 8° for the last ``criteria_hold`` steps *without falling* (never beyond ``fall_deg`` from
    upright) — a pole knocked over and swung up again has lost its balance, whatever it does next."""
    kicks, angle = np.asarray(kicks, np.float64), np.asarray(angle, np.float64)
    up = np.abs(angle[..., -criteria_hold:]) < math.radians(UPRIGHT_DEG)
    stood = np.all(np.abs(np.nan_to_num(angle, nan=np.pi)) <= math.radians(fall_deg), axis=-1)
    recovered = np.all(up, axis=-1) & stood & np.all(np.isfinite(angle), axis=-1) & np.asarray(finite, bool)
    sizes = np.unique(np.round(np.abs(kicks), 6))
    by_size = {float(s): float(recovered[np.isclose(np.abs(kicks), s)].mean()) for s in sizes}
    held = 0.0
    for s in sizes:
        if by_size[float(s)] < 1.0:
            break
        held = float(s)
    return {"kick": held, "recovered_by_kick": {f"{s:g}": r for s, r in by_size.items()}}
