"""A latency budget for the coefficient search (not in COM-PACT): predicted while searching, measured at the end.

    model = load_latency_model("runs/profile/latency_model.json", "policy")   # benchmarks.latency --profile-groups
    evaluate = with_predicted_latency(evaluate, model, groups)   # adds aggregate["predicted_latency_ms"] (P,)
    objective = Objective.max_sparsity().with_latency_budget(0.4)           # feasible only within 0.4 ms
    ...
    check = latency_check(cfg, params, groups, c, "policy", model, 0.4)      # the saved controller, timed

The search only sees the linear per-group model (``compact_jax.pruning.LatencyModel``, measured once on the target
machine); the controller it returns is compacted and timed on this machine (JAX, batch 1, numpy in/out, p50), and
``latency_check`` says whether that measurement meets the budget too.
"""

from __future__ import annotations

import json
import os
import time

import jax
import numpy as np

from compact_jax.deploy.runtimes import JaxRunner
from compact_jax.pruning import GroupSet, LatencyModel
from compact_jax.search.compacted import compacted_agent
from compact_jax.search.evaluate import Evaluator
from compact_jax.tdmpc.config import TDMPCConfig
from compact_jax.tdmpc.controller import controller_step, key_sequence
from compact_jax.tdmpc.controller import controller_kind


def load_latency_model(path: str | os.PathLike, controller: str, groups: GroupSet | None = None) -> LatencyModel:
    """The latency model of ``controller`` in a ``latency_model.json`` of ``benchmarks.latency --profile-groups``
    (``ValueError`` if unreadable, without that controller, or naming groups ``groups`` lacks)."""
    try:
        with open(path) as f:
            models = json.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"no latency model at {path} (make one: benchmarks.latency --profile-groups)") from None
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"latency model {path} is unreadable: {e}") from e
    if not isinstance(models, dict) or controller not in models:
        raise ValueError(f"latency model {path} has no {controller!r} controller (profile it with --controllers "
                         f"{controller})")
    model = LatencyModel.from_dict(models[controller])
    if groups is not None:
        unknown = sorted(set(dict(model.ms_per_unit)) - set(groups.names))
        if unknown:
            raise ValueError(f"latency model {path} names groups this agent lacks: {unknown[:5]}")
    return model


def with_predicted_latency(evaluate: Evaluator, model: LatencyModel, groups: GroupSet) -> Evaluator:
    """``evaluate`` whose ``aggregate`` metrics also hold ``predicted_latency_ms`` (P,) for the population."""
    predict = jax.jit(jax.vmap(lambda ci: model.predict(groups, ci)))

    def evaluate_with_latency(c) -> dict:
        out = evaluate(c)
        return {**out, "aggregate": {**out["aggregate"], "predicted_latency_ms": predict(c)}}

    return evaluate_with_latency


def measured_latency_ms(cfg: TDMPCConfig, params, controller: str, reps: int, seed: int = 0) -> dict[str, float]:
    """p50 / p90 batch-1 latency (ms) of the agent's control step under ``jax.jit``, numpy in → numpy out, the
    planner state carried from call to call."""
    step = controller_step(cfg, params, controller)
    run = JaxRunner(step.fn)
    rng = np.random.default_rng(seed)
    observations = [rng.integers(0, 256, cfg.model.obs_shape, dtype=np.uint8) for _ in range(4)]
    keys = key_sequence(seed, 8)
    inputs = step.initial_inputs(observations[0], keys[0])
    times = []
    for i in range(reps + 3):  # 3 warm-up calls, the first compiles
        start = time.perf_counter()
        outputs = run(*inputs)
        if i >= 3:
            times.append(time.perf_counter() - start)
        inputs = step.next_inputs(inputs, outputs, observations[i % 4], keys[i % 8])
    return {"p50_ms": float(np.percentile(times, 50)) * 1e3, "p90_ms": float(np.percentile(times, 90)) * 1e3}


def latency_check(cfg: TDMPCConfig, params, groups: GroupSet, c, controller: str, model: LatencyModel,
                  budget_ms: float, reps: int | None = None) -> dict:
    """The controller pruned with ``c``: its predicted and measured latency against ``budget_ms``.

    ``meets_budget`` judges the measured p50 as it is. A machine whose speed drifts (shared or throttled CPUs) can
    miss by its drift alone, so the dense controller is timed in the same check: ``speed_vs_profile`` is its measured
    latency over the model's dense latency, and ``meets_budget_at_profile_speed`` judges the measured p50 divided by
    it, i.e. at the speed the latency model was profiled at."""
    small_cfg, small = compacted_agent(cfg, params, groups, c)
    reps = reps or controller_kind(controller).latency_reps
    measured = measured_latency_ms(small_cfg, small, controller, reps)
    dense = measured_latency_ms(cfg, params, controller, reps)
    predicted = float(model.predict(groups, np.asarray(c, np.float32)))
    speed = dense["p50_ms"] / model.dense_ms
    return {"budget_ms": budget_ms, "predicted_ms": predicted, "measured_p50_ms": measured["p50_ms"],
            "measured_p90_ms": measured["p90_ms"], "dense_measured_p50_ms": dense["p50_ms"],
            "model_dense_ms": model.dense_ms, "meets_budget": bool(measured["p50_ms"] <= budget_ms),
            "speed_vs_profile": speed, "meets_budget_at_profile_speed": bool(measured["p50_ms"] / speed <= budget_ms),
            "runtime": "jax", "reps": reps, "model_info": {k: v for k, v in model.info if k != "machine"}}
