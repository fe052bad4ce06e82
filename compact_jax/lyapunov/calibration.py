"""Calibrate the verdict's criteria on the dense loop (COM-PACT, Sec. "Performance Evaluation Function").

The dense controller runs ``episodes`` verdict episodes (task + hold + kick, ``verdict.VerdictConfig``) from the
task's random starts of a calibration key stream that V was not trained on; ``metrics.calibrate_criteria`` sets the
band and the rise tolerance at a stated ``quantile`` of the task + hold part, and the full verdict is then applied to
the same episodes, so the calibration reports the false-rejection rate it accepted (with its interval).
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from compact_jax.envs.rollout import feedback
from compact_jax.envs.scripted import ScriptedController
from compact_jax.lyapunov.closed_loop import v_features, encode, kicked_episode, population_kicked_v, verdict_starts
from compact_jax.lyapunov.metrics import StabilityCriteria, calibrate_criteria
from compact_jax.lyapunov.model import LyapunovConfig, lyapunov_value
from compact_jax.lyapunov.verdict import VerdictConfig, episode_verdict, rate

BATCH = 64  # episodes per vmapped call
STILL_ANGLES = 61  # poles held still across the dead zone, for the pixel-jitter noise floor


def verdict_traces(params, v_variables, keys, *, env, cfg, lyap_cfg: LyapunovConfig, controller: str,
                   verdict: VerdictConfig, population=None, perturbation=None, progress=None) -> dict[str, np.ndarray]:
    """Verdict episodes of ``population`` (default: the dense ``params`` alone) on ``keys``, in batches of
    ``BATCH`` (one compilation): numpy ``v``, ``angle``, ``velocity`` ``(P, K, L+1)``, ``reward``, ``invalid``
    ``(P, K, L)``. ``progress(n)`` is called after each batch."""
    starts, kicks, act_keys = verdict_starts(keys, verdict.kick)
    if controller == "scripted":  # the state-feedback baseline (a V trained on its loop): no TD-MPC params
        return _scripted_traces(params, v_variables, starts, kicks, act_keys, env=env, cfg=cfg, lyap_cfg=lyap_cfg,
                                verdict=verdict, progress=progress)
    population = jax.tree.map(lambda x: x[None], params) if population is None else population
    kick_steps = jnp.full(kicks.shape, verdict.kick_step(env.episode_length), jnp.int32)
    parts = []
    n = keys.shape[0]
    for i in range(0, n, BATCH):
        idx = np.arange(i, i + BATCH) % n if n > BATCH else np.arange(n)  # pad the last batch: one shape
        trace = population_kicked_v(params, population, v_variables, starts[idx], kick_steps[idx], kicks[idx],
                                    act_keys[idx], env=env, cfg=cfg, lyap_cfg=lyap_cfg, controller=controller,
                                    length=verdict.length(env.episode_length), perturbation=perturbation)
        parts.append({k: np.asarray(getattr(trace, k)) for k in ("v", "angle", "velocity", "reward", "invalid")})
        if progress is not None:
            progress(min(BATCH, n - i))
    return {k: np.concatenate([p[k] for p in parts], axis=1)[:, :n] for k in parts[0]}


def _scripted_traces(params, v_variables, starts, kicks, act_keys, *, env, cfg, lyap_cfg, verdict, progress):
    act = feedback(ScriptedController(env.config))
    features = v_features(params, v_variables, cfg, lyap_cfg)
    kick_step, length = verdict.kick_step(env.episode_length), verdict.length(env.episode_length)
    run = jax.jit(jax.vmap(lambda s, k, key: kicked_episode(env, act, (), features, s, kick_step, k, key, length)))
    stacked, reward, invalid = run(starts, kicks, act_keys)
    if progress is not None:
        progress(int(kicks.shape[0]))
    out = {"v": stacked["v"], "angle": stacked["angle"], "velocity": stacked["velocity"], "reward": reward,
           "invalid": invalid}
    return {k: np.asarray(x)[None] for k, x in out.items()}


def still_pole_v(env, params, v_variables, cfg, lyap_cfg, deadzone_deg: float) -> np.ndarray:
    """V of the pole held still at angles across the balancing dead zone (the pixel jitter alone)."""
    dead = math.radians(deadzone_deg)
    obs = jax.jit(jax.vmap(lambda a: env.reset_to(a, jnp.zeros(())).obs))(jnp.linspace(-dead, dead, STILL_ANGLES))
    return np.asarray(lyapunov_value(lyap_cfg, v_variables, encode(cfg.model, params, obs)))


def calibrate_verdict(params, v_variables, keys, v_hanging: float, *, env, cfg, lyap_cfg, controllers: tuple[str, ...],
                      verdict: VerdictConfig, quantile: float, deadzone_deg: float, hold: int = 20,
                      progress=None) -> tuple[StabilityCriteria, dict[str, Any], dict[str, np.ndarray]]:
    """Criteria from the dense loops' verdict episodes on ``keys`` (each of ``controllers`` runs them: one band and
    one rise tolerance for every loop the verdict judges; the planner retries a failed swing-up, which the policy
    rarely does); returns them, what was measured (the full verdict's false rejections on the same episodes, in all
    and per controller) and the traces of the first controller."""
    runs = {c: {k: x[0] for k, x in verdict_traces(params, v_variables, keys, env=env, cfg=cfg, lyap_cfg=lyap_cfg,
                                                   controller=c, verdict=verdict, progress=progress).items()}
            for c in controllers}
    tr = {k: np.concatenate([runs[c][k] for c in controllers]) for k in runs[controllers[0]]}
    kick = verdict.kick_step(env.episode_length)
    v_still = still_pole_v(env, params, v_variables, cfg, lyap_cfg, deadzone_deg)
    criteria, info = calibrate_criteria(tr["v"][:, :kick + 1], tr["angle"][:, :kick + 1], v_still, v_hanging,
                                        hold=hold, quantile=quantile)
    judged = {c: episode_verdict(r["v"], r["angle"], r["velocity"], r["reward"], r["invalid"], criteria, verdict,
                                 env.episode_length) for c, r in runs.items()}
    info.update({
        "controllers": list(controllers),
        "verdict": verdict.to_dict(),
        "still_pole_angles_deg": deadzone_deg,
        "full_verdict": _full_verdict({k: np.concatenate([judged[c][k] for c in controllers])
                                       for k in ("certified", "settled", "return", "local_radius")}),
        "by_controller": {c: _full_verdict(j) for c, j in judged.items()},
    })
    return criteria, info, runs[controllers[0]]


def _full_verdict(per_episode: dict[str, np.ndarray]) -> dict[str, Any]:
    settled, certified = per_episode["settled"], per_episode["certified"]
    return {"certified": rate(int(certified.sum()), settled.size),
            "settled": rate(int(settled.sum()), settled.size),
            "false_rejections": int(np.sum(settled & ~certified)),
            "false_certificates": int(np.sum(certified & ~settled)),
            "return_mean": float(per_episode["return"].mean()),
            "local_radius_quantiles": dict(zip(("50", "90", "99", "max"), np.percentile(
                np.minimum(per_episode["local_radius"], 99.0), [50, 90, 99, 100]).round(4).tolist()))}
