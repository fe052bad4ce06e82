"""The stability verdict a control engineer can sign, in two named parts, with a stated confidence.

A **verdict episode** (``closed_loop.branched_episode``) is a *trunk* and three *branches* continued from the trunk's
last state (all times in agent steps of 0.16 s):

1. **task** (``T`` = 125 steps) from the task's random start: the swing-up; its reward is the return;
2. **hold** (``hold_steps``): the loop goes on, unpushed — long enough to see an in-band oscillation, an offset or a
   slow drift;
3. from the held state, three branches of ``branch_steps`` each: two **pushes in place** of ``±local_kick`` rad/s
   (≈ ½ the dense loop's margin: the loop should absorb them without falling — the *local* test), and the **large
   kick** of ``±kick`` rad/s (random sign; beyond the dense loop's margin, so it usually falls and swings up again —
   the *region-of-attraction* test).

Each episode is judged twice (``episode_verdict``):

- **physical** — what the simulator knows about the true state. *converges*: within 8° of upright from some step
  ≤ ``T`` through the hold; *still*: over the last ``hold_window`` steps of the hold (by default the whole hold)
  the RMS, the mean and the largest |θ| and the largest |θ̇| are within the dense loop's calibrated quantiles
  (``PhysicalCriteria``: an in-band oscillation, an offset equilibrium or a creeping drift fails — a loop that grows
  by 1.003 per step from a 1° deviation is 1.8° off by the end of a 200-step hold, where the dense pixel policy's
  |θ| never exceeded 4.5° and its RMS 1.8° in 128 episodes, and loops weakly unstable at upright drift out of the
  8° band within such a hold in most episodes); *local*: after each push in place the excursion is no larger than
  the dense loop's calibrated quantile (so the pole does not fall), it is back within 8° for the last
  ``criteria.hold`` steps, and the envelope of |θ| has decayed back to the loop's own unpushed level at least as far
  as the dense loop's calibrated quantile (``decay_ratio``: what is left of the push over the last ``decay_window``
  steps, above the hold's largest |θ|, relative to the push's excursion); *returns*: after the large kick back within 8° for the last ``criteria.hold`` steps
  and *contracting* (the largest |θ| there ≤ ``max_contraction`` of the largest over the ``contraction_window`` steps
  after the kick); *finite* states, actions and parameters; *earns* a task return > 0.
- **lyapunov** — COM-PACT's criterion on V (Sec. "Performance Evaluation Function", in absolute units,
  ``metrics.StabilityCriteria``): V in the band by the end of the task and through the hold with no climb above τ,
  its mean over the hold window no higher than the dense loops' calibrated quantile (``level``: the ultimate bound
  in V — the band is V's noise ceiling, ≈ 30× where the dense loop sits, so an offset or an oscillation stays under
  the band but lifts the held mean), and back in the band at the end of every branch; finite; earns.

A controller's episodes give each part a count, a rate and its 95 % Clopper–Pearson interval (``rate``); the **gate**
(``criterion``: ``both`` by default, or ``physical`` / ``lyapunov``) is what a verification tests, sequentially
(``sequential.SequentialTest``: "rate ≤ 1 − risk" against "rate ≥ 1 − risk/2", stated α and β). What each part
proves and what it does not: the physical part is a sampled statement about the true state of *this* simulator
(the pushes, the hold, the starts), not a proof for all states; the Lyapunov part is what a learned certificate on the
latents says — it can reject loops that physically settle (its rise rule is transient-sensitive), and it sees an
offset or an in-band oscillation only through ``level``, as far as V's shape near upright separates them from the
dense loop's jitter (V is not symmetric in θ: an offset to one side lifts it much more than to the other).

The **disturbance margin** (``margin``): margin episodes are verdict trunks whose branches are pushes of every size
of ``margin_kicks``, both signs, on ``margin_starts`` starts (so ``2·margin_starts`` episodes per size); the margin is
the largest push from which this and every smaller one recovered in every episode (back within 8° for the last
``criteria.hold`` steps and never beyond 90°), reported with each size's recovered rate and interval. A pruned loop
keeps the dense loop's margin within ``margin_tolerance`` or the physical part fails it.

Host-side numpy on traces (``closed_loop.population_verdict_v`` makes them).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from compact_jax.lyapunov.metrics import StabilityCriteria, episode_metrics
from compact_jax.presets import preset

UPRIGHT_DEG = 8.0  # the task's upright band (dm_control's), the physical truth's tolerance
FALL_DEG = 90.0  # a pole pushed beyond this has fallen
CRITERIA = ("both", "physical", "lyapunov")  # what the gate asks
PARTS = ("physical", "lyapunov")
# The tests of each part, each of which must hold (what a rejection reports as failed).
PHYSICAL_TESTS = ("finite", "earns", "converges", "still", "local", "returns")
LYAPUNOV_TESTS = ("finite", "earns", "v_held", "v_level", "v_branches")
LOCAL_BRANCHES = (0, 1)  # the pushes in place, + and −
KICK_BRANCH = 2  # the large kick


@dataclasses.dataclass(frozen=True)
class PhysicalCriteria:
    """The physical part's thresholds, calibrated on the dense loop at a stated quantile (``calibrate_physical``):
    over the hold window the RMS of θ (``rms_deg``), |mean θ| (``offset_deg``), the largest |θ| (``max_deg``) and
    the largest |θ̇| (``speed``, rad/s); after a push in place the largest excursion |θ| (``peak_deg``) and the envelope ratio (``decay``).
    Stored with V (``lyapunov.io``)."""

    rms_deg: float = 2.0
    offset_deg: float = 1.5
    max_deg: float = 5.0
    speed: float = 1.5
    peak_deg: float = 8.0
    decay: float = 0.5

    def __post_init__(self):
        for f in dataclasses.fields(self):
            x = getattr(self, f.name)
            # decay may be 0 (every calibration push left nothing above the loop's own level); the rest are sizes
            number = not isinstance(x, bool) and isinstance(x, (int, float)) and math.isfinite(x)
            if not (number and (x >= 0 if f.name == "decay" else x > 0)):
                raise ValueError(f"physical criterion {f.name} must be a finite number "
                                 f"{'>= 0' if f.name == 'decay' else '> 0'}, got {x!r}")

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PhysicalCriteria":
        names = {f.name for f in dataclasses.fields(cls)}
        if not isinstance(d, dict) or set(d) != names:
            found = sorted(d) if isinstance(d, dict) else type(d).__name__
            raise ValueError(f"not a PhysicalCriteria dict: fields {found}, expected {sorted(names)}")
        return cls(**d)


@dataclasses.dataclass(frozen=True)
class VerdictConfig:
    """Settings of the verdict (module docstring). Steps are agent steps (0.16 s each)."""

    hold_steps: int = 200
    hold_window: int = 200
    branch_steps: int = 75
    local_kick: float = 0.2
    kick: float = 1.0
    decay_window: int = 15
    contraction_window: int = 25
    max_contraction: float = 0.5
    criterion: str = "both"
    risk: float = 0.05
    confidence: float = 0.95
    beta: float = 0.05
    max_episodes: int = 200
    margin_kicks: tuple[float, ...] = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.6, 1.0)
    margin_starts: int = 10
    margin_tolerance: float = 0.1

    def __post_init__(self):
        for name in ("hold_steps", "hold_window", "branch_steps", "decay_window", "contraction_window",
                     "margin_starts", "max_episodes"):
            x = getattr(self, name)
            if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or x < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {x!r}")
        for name in ("kick", "local_kick"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be finite and > 0, got {getattr(self, name)}")
        if self.criterion not in CRITERIA:
            raise ValueError(f"criterion must be one of {CRITERIA}, got {self.criterion!r}")
        if not 0 < self.risk < 1 or not 0.5 < self.confidence < 1 or not 0 < self.beta < 0.5:
            raise ValueError(f"risk in (0, 1), confidence in (0.5, 1) and beta in (0, 0.5), got {self.risk}, "
                             f"{self.confidence}, {self.beta}")
        if not self.margin_kicks or any(not (math.isfinite(k) and k > 0) for k in self.margin_kicks) \
                or list(self.margin_kicks) != sorted(set(self.margin_kicks)):
            raise ValueError(f"margin_kicks must be increasing finite kicks > 0, got {self.margin_kicks}")
        if not (math.isfinite(self.margin_tolerance) and self.margin_tolerance >= 0):
            raise ValueError(f"margin_tolerance must be finite and >= 0, got {self.margin_tolerance}")
        if not 0 < self.max_contraction < 1:
            raise ValueError(f"max_contraction must be in (0, 1), got {self.max_contraction}")
        if self.hold_window > self.hold_steps:
            raise ValueError(f"hold_window ({self.hold_window}) must not exceed hold_steps ({self.hold_steps})")
        if self.contraction_window + 20 > self.branch_steps or 2 * self.decay_window > self.branch_steps:
            raise ValueError(f"branch_steps ({self.branch_steps}) must exceed contraction_window + 20 and "
                             f"2 x decay_window")

    @preset
    def default(cls) -> "VerdictConfig":
        return cls()

    @preset
    def tiny(cls) -> "VerdictConfig":
        """For tests: a short hold, two margin kicks, one margin start; the branches as long as the default's, since
        a fall after the large kick and a new swing-up need them."""
        return cls(hold_steps=12, hold_window=12, margin_kicks=(0.5, 2.0), margin_starts=1)

    def replace(self, **changes) -> "VerdictConfig":
        return dataclasses.replace(self, **changes)

    def trunk_length(self, task_steps: int) -> int:
        """Agent steps of a verdict episode's trunk (task + hold)."""
        return task_steps + self.hold_steps

    def steps(self, task_steps: int) -> int:
        """Agent steps one verdict episode runs: the trunk and its three branches."""
        return self.trunk_length(task_steps) + len(LOCAL_BRANCHES + (KICK_BRANCH,)) * self.branch_steps

    def branch_kicks(self, signs) -> np.ndarray:
        """Per episode (the large kick's random ``signs`` ``(K,)``), the pushes of its branches ``(K, 3)``: +local,
        −local, sign·kick."""
        signs = np.asarray(signs, np.float32).reshape(-1, 1)
        local = np.broadcast_to(np.asarray([self.local_kick, -self.local_kick], np.float32), (signs.shape[0], 2))
        return np.concatenate([local, signs * np.float32(self.kick)], axis=1)

    def sequential(self, max_episodes: int | None = None, alpha: float | None = None):
        """The verification's sequential test at this risk (``sequential.SequentialTest.at_risk``), with error rate
        ``alpha`` (default ``1 − confidence``; a confirmation spends a share of it)."""
        from compact_jax.lyapunov.sequential import SequentialTest

        return SequentialTest.at_risk(self.risk, 1.0 - self.confidence if alpha is None else alpha, self.beta,
                                      self.max_episodes if max_episodes is None else max_episodes)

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
    """The one-sided lower bound (``lower_bound``) of the rate ``k / n`` clears ``1 − risk``."""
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
    one-sided 95 % lower bound (rate ``None`` for ``n = 0``)."""
    return {"k": int(k), "n": int(n), "rate": (k / n) if n else None,
            "interval": list(clopper_pearson(k, n, confidence)), "lower_bound": lower_bound(k, n, confidence)}


# -- per-episode verdict ------------------------------------------------------------------------------------------
def _upright(angle: np.ndarray) -> np.ndarray:
    return np.abs(np.nan_to_num(angle, nan=np.pi)) < math.radians(UPRIGHT_DEG)


def _held_from(mask: np.ndarray, by: int) -> np.ndarray:
    """``mask`` holds from some step ``≤ by`` through the last step."""
    tail = np.flip(np.cumprod(np.flip(mask, -1), axis=-1), -1).astype(bool)  # tail[t] = all(mask[t:])
    return tail[..., : by + 1].any(axis=-1)


def hold_statistics(angle: np.ndarray, velocity: np.ndarray, window: int) -> dict[str, np.ndarray]:
    """Over the last ``window`` steps of trunk traces ``(..., Lt+1)``: RMS of θ, |mean θ| and the largest |θ|
    (degrees), the largest |θ̇| (rad/s); NaN states give ``inf``."""
    a, w = np.asarray(angle, np.float64)[..., -window:], np.asarray(velocity, np.float64)[..., -window:]
    bad = ~(np.all(np.isfinite(a), axis=-1) & np.all(np.isfinite(w), axis=-1))
    rms = np.degrees(np.sqrt(np.mean(np.nan_to_num(a) ** 2, axis=-1)))
    offset = np.degrees(np.abs(np.mean(np.nan_to_num(a), axis=-1)))
    largest = np.degrees(np.max(np.abs(np.nan_to_num(a)), axis=-1))
    speed = np.max(np.abs(np.nan_to_num(w)), axis=-1)
    return {k: np.where(bad, np.inf, x) for k, x in (("rms_deg", rms), ("offset_deg", offset), ("max_deg", largest),
                                                     ("speed", speed))}


def hold_floor(angle: np.ndarray, window: int) -> np.ndarray:
    """The loop's own unpushed level: the largest |θ| over the last ``window`` steps of trunk traces ``(..., Lt+1)``."""
    return np.max(np.abs(np.nan_to_num(np.asarray(angle, np.float64)[..., -window:], nan=np.pi)), axis=-1)


def decay_ratio(branch_angle: np.ndarray, floor: np.ndarray, window: int) -> np.ndarray:
    """How much of a push is left at the end of a branch, over the loop's own unpushed level ``floor`` (per episode,
    ``hold_floor``): the excess of the largest |θ| over the last ``window`` steps above the floor, relative to the
    excess over steps 1 … ``window`` (the push's own excursion; at least 0.5°). 0 for a loop back at its level;
    ``inf`` for non-finite traces. The loop's own jitter bounds what it can resolve (the floor is one episode's)."""
    a = np.abs(np.asarray(branch_angle, np.float64))
    f = np.asarray(floor, np.float64).reshape(np.shape(floor) + (1,) * (a.ndim - 1 - np.ndim(floor)))
    first = np.maximum(np.max(a[..., 1:window + 1], axis=-1) - f, math.radians(0.5))
    ratio = np.maximum(np.max(a[..., -window:], axis=-1) - f, 0.0) / first
    return np.where(np.all(np.isfinite(a), axis=-1), ratio, np.inf)


def push_peak_deg(branch_angle: np.ndarray) -> np.ndarray:
    """The largest |θ| (degrees) of branch traces ``(..., Lb+1)`` after the push; ``inf`` for non-finite traces."""
    a = np.abs(np.asarray(branch_angle, np.float64)[..., 1:])
    return np.where(np.all(np.isfinite(a), axis=-1), np.degrees(a.max(axis=-1)), np.inf)


def episode_verdict(trace: dict[str, np.ndarray], criteria: StabilityCriteria, physical: PhysicalCriteria,
                    config: VerdictConfig, task_steps: int, finite_params=True) -> dict[str, np.ndarray]:
    """Per-episode verdict of verdict traces (``closed_loop.VerdictTrace``'s fields, numpy, leading shape ``(...,)``
    the episodes; branches in ``VerdictConfig.branch_kicks`` order); ``finite_params``: per controller (broadcast over
    the episode axis, the last of the leading ones).

    Returns numpy arrays ``(...)``: ``physical``, ``lyapunov`` and ``gate`` (the ``criterion``'s pass), each part's
    tests (``PHYSICAL_TESTS``, ``LYAPUNOV_TESTS``), what they measured (``rms_deg``, ``offset_deg``, ``speed``,
    ``peak_deg`` and ``decay`` — the worse of the two pushes —, ``contraction``, ``max_rise``, ``violations``, ``settle_step``,
    ``return``)."""
    v, angle, velocity = (np.asarray(trace[k], np.float32) for k in ("v", "angle", "velocity"))
    reward, invalid = np.asarray(trace["reward"], np.float32), np.asarray(trace["invalid"])
    bv, ba, bw = (np.asarray(trace[k], np.float32) for k in ("branch_v", "branch_angle", "branch_velocity"))
    b_invalid = np.asarray(trace["branch_invalid"])
    trunk = config.trunk_length(task_steps)
    if v.shape[-1] != trunk + 1 or reward.shape[-1] != trunk:
        raise ValueError(f"verdict trunks need {trunk + 1} states and {trunk} rewards, got {v.shape[-1]} and "
                         f"{reward.shape[-1]}")
    if ba.shape[-2:] != (3, config.branch_steps + 1):
        raise ValueError(f"verdict episodes need 3 branches of {config.branch_steps + 1} states, got "
                         f"{ba.shape[-2:]}")
    finite = (np.all(np.isfinite(v), -1) & np.all(np.isfinite(angle), -1) & np.all(np.isfinite(velocity), -1)
              & ~np.any(invalid, -1) & np.all(np.isfinite(bv), (-2, -1)) & np.all(np.isfinite(ba), (-2, -1))
              & np.all(np.isfinite(bw), (-2, -1)) & ~np.any(b_invalid, (-2, -1))
              & np.broadcast_to(np.asarray(finite_params, bool)[..., None], v.shape[:-1]))
    task_return = reward[..., :task_steps].sum(axis=-1)
    earns = task_return > 0

    # physical
    converges = _held_from(_upright(angle), task_steps)
    stats = hold_statistics(angle, velocity, config.hold_window)
    still = ((stats["rms_deg"] <= physical.rms_deg) & (stats["offset_deg"] <= physical.offset_deg)
             & (stats["max_deg"] <= physical.max_deg) & (stats["speed"] <= physical.speed))
    local_a = ba[..., list(LOCAL_BRANCHES), :]
    decay = decay_ratio(local_a, hold_floor(angle, config.hold_window), config.decay_window).max(axis=-1)
    peak = push_peak_deg(local_a).max(axis=-1)
    local = ((peak <= physical.peak_deg) & (decay <= physical.decay)
             & np.all(_upright(local_a[..., -criteria.hold:]), axis=(-2, -1)))
    kicked = ba[..., KICK_BRANCH, :]
    pushed = np.abs(kicked[..., 1:1 + config.contraction_window]).max(axis=-1)
    left = np.abs(kicked[..., -criteria.hold:]).max(axis=-1)
    contraction = np.nan_to_num(left / np.maximum(pushed, math.radians(1.0)), nan=np.inf)
    returns = np.all(_upright(kicked[..., -criteria.hold:]), axis=-1) & (contraction <= config.max_contraction)
    physical_ok = finite & earns & converges & still & local & returns

    # lyapunov
    held = {k: np.asarray(x) for k, x in
            episode_metrics(v, dataclasses.replace(criteria, hold=config.hold_steps)).items()}
    v_held = held["stable"].astype(bool)
    held_mean = np.nan_to_num(v[..., -config.hold_window:].mean(axis=-1), nan=np.inf)
    v_level = held_mean <= criteria.level
    v_branches = np.all(np.nan_to_num(bv[..., -criteria.hold:], nan=np.inf) <= criteria.band, axis=(-2, -1))
    lyapunov_ok = finite & earns & v_held & v_level & v_branches

    gate = {"both": physical_ok & lyapunov_ok, "physical": physical_ok, "lyapunov": lyapunov_ok}[config.criterion]
    return {
        "gate": gate, "physical": physical_ok, "lyapunov": lyapunov_ok,
        "finite": finite, "earns": earns, "converges": converges, "still": still, "local": local,
        "returns": returns, "v_held": v_held, "v_level": v_level, "v_branches": v_branches,
        "held_mean_v": held_mean,
        **stats, "peak_deg": peak, "decay": decay, "contraction": contraction,
        "max_rise": held["max_rise"], "violations": held["violations"], "settle_step": held["settle_step"],
        "return": task_return,
    }


def summary(per_episode: dict[str, np.ndarray], confidence: float = 0.95, on: np.ndarray | None = None
            ) -> dict[str, Any]:
    """One controller's episodes (1-D arrays): each part's and the gate's count, rate and interval, the episodes
    V rejects although the physical part passes (``v_rejects_physical``), which tests failed, the mean return; ``on``
    restricts the rates to those episodes (the starts where the dense loop passes the gate) as ``*_on``."""
    m = per_episode
    n = int(np.size(m["gate"]))
    phys, lyap = np.asarray(m["physical"], bool), np.asarray(m["lyapunov"], bool)
    out = {
        "episodes": n,
        **{part: rate(int(np.sum(m[part])), n, confidence) for part in ("gate",) + PARTS},
        "v_rejects_physical": rate(int(np.sum(phys & ~lyap)), int(phys.sum()), confidence),
        "return_mean": float(np.mean(m["return"])) if n else None,
        "failed_tests": {"physical": {t: int(np.sum(~np.asarray(m[t], bool))) for t in PHYSICAL_TESTS},
                         "lyapunov": {t: int(np.sum(~np.asarray(m[t], bool))) for t in LYAPUNOV_TESTS}},
    }
    if on is not None:
        on = np.asarray(on, bool)
        for part in ("gate",) + PARTS:
            out[f"{part}_on"] = rate(int(np.sum(np.asarray(m[part], bool) & on)), int(on.sum()), confidence)
    return out


# -- the disturbance margin ---------------------------------------------------------------------------------------
def margin_branch_kicks(config: VerdictConfig) -> np.ndarray:
    """The pushes of a margin episode's branches: every size of ``margin_kicks``, + then −: ``(2·sizes,)``."""
    k = np.asarray(config.margin_kicks, np.float32)
    return np.concatenate([k, -k])


def margin(kicks: np.ndarray, branch_angle: np.ndarray, criteria_hold: int, finite=True,
           confidence: float = 0.95) -> dict[str, Any]:
    """The largest push from which this and every smaller one recovered in every episode (``0.0`` if the smallest
    failed), from margin branches ``branch_angle`` ``(n, B, Lb+1)`` pushed by ``kicks`` ``(B,)``; plus each size's
    recovered count, rate and interval. Recovered: back within 8° for the last ``criteria_hold`` steps *without
    falling* (never beyond 90° from upright): a pole knocked over and swung up again has lost its balance."""
    kicks, a = np.asarray(kicks, np.float64), np.asarray(branch_angle, np.float64)
    stood = np.all(np.abs(np.nan_to_num(a, nan=np.pi)) <= math.radians(FALL_DEG), axis=-1)
    recovered = np.all(_upright(a[..., -criteria_hold:]), axis=-1) & stood \
        & np.asarray(finite, bool).reshape(-1, *([1] * (a.ndim - 2)))
    sizes = np.unique(np.round(np.abs(kicks), 6))
    by_size = {}
    for s in sizes:
        hit = recovered[:, np.isclose(np.abs(kicks), s)]
        by_size[f"{s:g}"] = rate(int(hit.sum()), int(hit.size), confidence)
    held = 0.0
    for s in sizes:
        r = by_size[f"{s:g}"]
        if r["k"] < r["n"]:
            break
        held = float(s)
    return {"kick": held, "episodes_per_size": int(recovered.shape[0] * 2),
            "recovered_by_kick": {s: r["rate"] for s, r in by_size.items()}, "by_kick": by_size}


def margin_kept(pruned: dict[str, Any], dense: dict[str, Any], tolerance: float) -> bool:
    """The pruned loop's margin is within ``tolerance`` rad/s of the dense loop's."""
    return pruned["kick"] >= dense["kick"] - tolerance - 1e-9
