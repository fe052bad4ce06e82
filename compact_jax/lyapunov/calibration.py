"""Calibrate the verdict's criteria on the dense loop (COM-PACT, Sec. "Performance Evaluation Function").

The dense controller runs ``episodes`` verdict episodes (trunk + branches, ``verdict.VerdictConfig``) from the
task's random starts of a calibration key stream that V was not trained on; ``metrics.calibrate_criteria`` sets V's
band and rise tolerance at a stated ``quantile`` of the trunks, ``calibrate_physical`` the physical part's thresholds
at the same quantile, and the full verdict is then applied to the same episodes, so the calibration reports the
false-rejection rate it accepted per part (with its interval).
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from compact_jax.envs.rollout import feedback
from compact_jax.envs.scripted import ScriptedController
from compact_jax.lyapunov.closed_loop import (TRACE_FIELDS, branched_episode, encode, population_verdict_v,
                                              v_features, verdict_starts)
from compact_jax.lyapunov.metrics import StabilityCriteria, upper_quantile, calibrate_criteria
from compact_jax.lyapunov.model import LyapunovConfig, lyapunov_value
from compact_jax.lyapunov.verdict import (LOCAL_BRANCHES, UPRIGHT_DEG, PhysicalCriteria, VerdictConfig, decay_ratio,
                                          episode_verdict, hold_floor, hold_statistics, margin_branch_kicks, push_peak_deg,
                                          rate)

# episodes per vmapped call: 64 on a CPU (two cores gain nothing from more), 512 on an accelerator (the batch is its
# parallelism); XLA's rounding depends on the batch, so numbers compare on one platform only
BATCH = 64 if jax.default_backend() == "cpu" else 512
STILL_ANGLES = 61  # poles held still across the dead zone, for the pixel-jitter noise floor


def verdict_traces(params, v_variables, keys, *, env, cfg, lyap_cfg: LyapunovConfig, controller: str,
                   verdict: VerdictConfig, population=None, perturbation=None, progress=None, margin=False
                   ) -> dict[str, np.ndarray]:
    """Verdict episodes (``closed_loop.branched_episode``: the trunk and the branches of ``verdict.branch_kicks``;
    with ``margin`` the branches of ``verdict.margin_branch_kicks`` instead) of ``population`` (default: the dense
    ``params`` alone) on ``keys``, in batches of ``BATCH`` (one compilation): numpy ``VerdictTrace`` fields with
    leading axes ``(P, K)``. ``progress(n)`` is called after each batch."""
    starts, signs, act_keys = verdict_starts(keys)
    kicks = np.broadcast_to(margin_branch_kicks(verdict), (keys.shape[0], 2 * len(verdict.margin_kicks))) if margin \
        else verdict.branch_kicks(np.asarray(signs))
    kicks = jnp.asarray(kicks)
    trunk = verdict.trunk_length(env.episode_length)
    if controller == "scripted":  # the state-feedback baseline (a V trained on its loop): no TD-MPC params
        act = feedback(ScriptedController(env.config))
        features = v_features(params, v_variables, cfg, lyap_cfg)
        run = jax.jit(jax.vmap(lambda s, k, key: branched_episode(env, act, (), features, s, k, key, trunk,
                                                                  verdict.branch_steps)))
        out = run(starts, kicks, act_keys)
        if progress is not None:
            progress(int(keys.shape[0]))
        return {k: np.asarray(out[k])[None] for k in TRACE_FIELDS}
    population = jax.tree.map(lambda x: x[None], params) if population is None else population
    parts = []
    n = keys.shape[0]
    for i in range(0, n, BATCH):
        idx = np.arange(i, i + BATCH) % n if n > BATCH else np.arange(n)  # pad the last batch: one shape
        trace = population_verdict_v(params, population, v_variables, starts[idx], kicks[idx], act_keys[idx],
                                     env=env, cfg=cfg, lyap_cfg=lyap_cfg, controller=controller, trunk_length=trunk,
                                     branch_length=verdict.branch_steps, perturbation=perturbation)
        parts.append({k: np.asarray(getattr(trace, k)) for k in TRACE_FIELDS})
        if progress is not None:
            progress(min(BATCH, n - i))
    return {k: np.concatenate([p[k] for p in parts], axis=1)[:, :n] for k in parts[0]}


def still_pole_v(env, params, v_variables, cfg, lyap_cfg, deadzone_deg: float) -> np.ndarray:
    """V of the pole held still at angles across the balancing dead zone (the pixel jitter alone)."""
    dead = math.radians(deadzone_deg)
    obs = jax.jit(jax.vmap(lambda a: env.reset_to(a, jnp.zeros(())).obs))(jnp.linspace(-dead, dead, STILL_ANGLES))
    return np.asarray(lyapunov_value(lyap_cfg, v_variables, encode(cfg.model, params, obs)))


def calibrate_physical(trace: dict[str, np.ndarray], verdict: VerdictConfig, task_steps: int, quantile: float
                       ) -> tuple[PhysicalCriteria, dict[str, Any]]:
    """``PhysicalCriteria`` at the ``quantile`` of the dense loop's verdict episodes ``trace`` (``VerdictTrace``
    fields, leading axis the episodes): the hold window's RMS, offset and speed and the pushes' excursion over the
    episodes that converge, the pushes' decay over those whose pushes in place stay upright. Returns them and what was measured."""
    angle, velocity, ba = (np.asarray(trace[k]) for k in ("angle", "velocity", "branch_angle"))
    up = np.abs(angle) < math.radians(UPRIGHT_DEG)
    tail = np.flip(np.cumprod(np.flip(up, -1), axis=-1), -1).astype(bool)
    converged = tail[:, : task_steps + 1].any(axis=-1)
    if not converged.any():
        raise ValueError("no calibration episode converges: the dense loop is not stable, nothing to calibrate")
    stats = hold_statistics(angle[converged], velocity[converged], verdict.hold_window)
    local = ba[:, list(LOCAL_BRANCHES)]
    stayed = converged & np.all(np.abs(local) < math.radians(UPRIGHT_DEG), axis=(-2, -1))
    peak = push_peak_deg(local[converged]).max(axis=-1)
    floor = hold_floor(angle, verdict.hold_window)
    decay = decay_ratio(local[stayed], floor[stayed], verdict.decay_window).max(axis=-1) if stayed.any() \
        else np.asarray([1.0])
    values = {**stats, "peak_deg": peak, "decay": decay}
    physical = PhysicalCriteria(**{k: upper_quantile(x, quantile) for k, x in values.items()})
    info = {"quantile": quantile, "converged_episodes": int(converged.sum()),
            "local_upright_episodes": int(stayed.sum()),
            "quantiles": {k: dict(zip(("50", "90", "99", "max"), np.percentile(x, [50, 90, 99, 100]).round(4)
                                      .tolist())) for k, x in values.items()}}
    return physical, info


def calibrate_verdict(params, v_variables, keys, v_hanging: float, *, env, cfg, lyap_cfg, controllers: tuple[str, ...],
                      verdict: VerdictConfig, quantile: float, deadzone_deg: float, hold: int = 20,
                      physical_quantile: float = 0.999, progress=None
                      ) -> tuple[StabilityCriteria, dict[str, PhysicalCriteria], dict[str, Any], dict[str, np.ndarray]]:
    """Both parts' criteria from the dense loops' verdict episodes on ``keys`` (each of ``controllers`` runs them):
    V's band, rise tolerance and held level from all the trunks together (``metrics.calibrate_criteria``: one V criterion for
    every loop the verdict judges; the planner retries a failed swing-up, which the policy rarely does), and the
    physical thresholds per controller (``calibrate_physical``: a pruned policy is held to the dense policy's
    stillness, a pruned planner to the dense planner's) at ``physical_quantile`` (each of its five statistics then
    rejects about ``1 − physical_quantile`` of fresh dense episodes). Returns them, what was measured (the verdict's false
    rejections on the same episodes per part, in all and per controller) and the traces of the first controller."""
    runs = {c: {k: x[0] for k, x in verdict_traces(params, v_variables, keys, env=env, cfg=cfg, lyap_cfg=lyap_cfg,
                                                   controller=c, verdict=verdict, progress=progress).items()}
            for c in controllers}
    tr = {k: np.concatenate([runs[c][k] for c in controllers]) for k in runs[controllers[0]]}
    v_still = still_pole_v(env, params, v_variables, cfg, lyap_cfg, deadzone_deg)
    criteria, info = calibrate_criteria(tr["v"], tr["angle"], v_still, v_hanging, hold=hold, quantile=quantile,
                                        level_window=verdict.hold_window)
    physical, physical_info = {}, {}
    for c, r in runs.items():
        physical[c], physical_info[c] = calibrate_physical(r, verdict, env.episode_length, physical_quantile)
    judged = {c: episode_verdict(r, criteria, physical[c], verdict, env.episode_length) for c, r in runs.items()}
    info.update({
        "controllers": list(controllers),
        "verdict": verdict.to_dict(),
        "still_pole_angles_deg": deadzone_deg,
        "physical": physical_info,
        "full_verdict": _full_verdict({k: np.concatenate([judged[c][k] for c in controllers])
                                       for k in ("gate", "physical", "lyapunov", "return")}),
        "by_controller": {c: _full_verdict(j) for c, j in judged.items()},
    })
    return criteria, physical, info, runs[controllers[0]]


def _full_verdict(per_episode: dict[str, np.ndarray]) -> dict[str, Any]:
    phys, lyap = per_episode["physical"], per_episode["lyapunov"]
    n = phys.size
    return {"physical": rate(int(phys.sum()), n), "lyapunov": rate(int(lyap.sum()), n),
            "both": rate(int((phys & lyap).sum()), n),
            "v_rejects_physical": int(np.sum(phys & ~lyap)), "v_accepts_unphysical": int(np.sum(lyap & ~phys)),
            "return_mean": float(per_episode["return"].mean())}
