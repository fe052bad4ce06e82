"""A latency budget in the coefficient search (compact_jax.search.latency, Objective.with_latency_budget): the
budget makes over-budget controllers infeasible and penalised; the latency model is read and checked; the saved
controller's latency is predicted and measured. (No speed is asserted: it depends on the machine.)"""

import json

import jax
import numpy as np
import pytest

from compact_jax.pruning import LatencyModel, find_groups
from compact_jax.search.closed_loop import told_closed_loop_fn, told_example_inputs
from compact_jax.search.latency import latency_check, load_latency_model
from compact_jax.search.objective import Objective
from compact_jax.tdmpc.config import TDMPCConfig
from compact_jax.tdmpc.model import TOLD, init_params


def _metrics(predicted):
    n = len(predicted)
    return {"all_stable": np.ones(n, bool), "return_mean": np.full(n, 800.0), "stable_fraction": np.ones(n),
            "final_v_mean": np.zeros(n), "sum_increase": np.zeros(n), "predicted_latency_ms": np.asarray(predicted)}


def test_a_latency_budget_is_a_feasibility_constraint_with_a_penalty():
    s, m = np.array([0.1, 0.1, 0.1]), _metrics([1.0, 2.0, 3.0])
    free = Objective.max_sparsity()
    budget = free.with_latency_budget(2.0)
    assert free.feasible(s, m).tolist() == [True, True, True]
    assert budget.feasible(s, m).tolist() == [True, True, False]
    f_free, f_budget = np.asarray(free.fitness(s, m)), np.asarray(budget.fitness(s, m))
    np.testing.assert_allclose(f_budget[:2], f_free[:2])
    assert f_budget[2] == pytest.approx(f_free[2] + budget.latency_weight * 0.5)
    with pytest.raises(ValueError, match="latency budget"):
        free.with_latency_budget(0.0)


def test_latency_model_file_and_check_of_the_saved_controller(tmp_path):
    cfg = TDMPCConfig.tiny()
    params = init_params(cfg.model, jax.random.key(0))
    groups = find_groups(told_closed_loop_fn(TOLD(cfg.model)), params, *told_example_inputs(cfg.model))
    model = LatencyModel(0.5, ((groups.names[0], 0.01),))
    path = tmp_path / "latency_model.json"
    path.write_text(json.dumps({"policy": model.to_dict()}))
    assert load_latency_model(path, "policy", groups) == model
    with pytest.raises(ValueError, match="no 'plan' controller"):
        load_latency_model(path, "plan")
    path.write_text(json.dumps({"policy": {**model.to_dict(), "ms_per_unit": {"nope/Dense_0": 1.0}}}))
    with pytest.raises(ValueError, match="groups this agent lacks"):
        load_latency_model(path, "policy", groups)
    with pytest.raises(FileNotFoundError, match="profile-groups"):
        load_latency_model(tmp_path / "missing.json", "policy")
    c = np.full(len(groups), 0.5, np.float32)
    check = latency_check(cfg, params, groups, c, "policy", model, budget_ms=1e3, reps=5)
    assert check["predicted_ms"] == pytest.approx(float(model.predict(groups, c)))
    assert check["predicted_ms"] < model.dense_ms
    assert 0 < check["measured_p50_ms"] <= check["measured_p90_ms"] and check["meets_budget"]
    assert check["dense_measured_p50_ms"] > 0 and check["runtime"] == "jax"
    assert check["speed_vs_profile"] == pytest.approx(check["dense_measured_p50_ms"] / check["model_dense_ms"])
    assert check["meets_budget_at_profile_speed"] == (
        check["measured_p50_ms"] / check["speed_vs_profile"] <= check["budget_ms"])
