"""benchmarks.latency end to end on a tiny agent: every runtime times dense and compacted controllers, the rows
carry params and FLOPs, speed-ups sit beside FLOP ratios, Fig. 1 is drawn; bad input fails first. (No speeds are
asserted: they depend on the machine.)"""

from __future__ import annotations

import json

import jax
import pytest

import numpy as np

from benchmarks import latency
from compact_jax.pruning import PruningPlan, find_groups
from compact_jax.search.closed_loop import told_closed_loop_fn, told_example_inputs
from compact_jax.search.compacted import compacted_agent, save_pruned_agent
from compact_jax.tdmpc.checkpoint import save_agent
from compact_jax.tdmpc.config import TDMPCConfig
from compact_jax.tdmpc.model import TOLD, init_params


def test_latency_benchmark_on_a_tiny_agent(tmp_path):
    cfg = TDMPCConfig.tiny()
    params = init_params(cfg.model, jax.random.key(0))
    agent = save_agent(tmp_path / "agent", cfg, params, integrator="euler")
    groups = find_groups(told_closed_loop_fn(TOLD(cfg.model)), params, *told_example_inputs(cfg.model))
    c = np.full(len(groups), 0.25, np.float32)
    pruned = save_pruned_agent(tmp_path / "pruned_model", *compacted_agent(cfg, params, groups, c),
                               PruningPlan(groups, tuple(map(float, c))), integrator="euler")
    with pytest.raises(SystemExit, match="--reps"):
        latency.main(["--out", str(tmp_path / "bad"), "--reps", "0", "--checkpoint", str(agent)])
    with pytest.raises(SystemExit, match="no TD-MPC checkpoint at"):
        latency.main(["--out", str(tmp_path / "bad2"), "--checkpoint", str(agent), "--models", str(tmp_path / "x")])
    assert not (tmp_path / "bad").exists()
    out = tmp_path / "lat"
    latency.main(["--out", str(out), "--checkpoint", str(agent), "--sparsities", "40", "--round-kept", "2",
                  "--reps", "3", "--controllers", "policy", "--runtimes", "jax", "onnxruntime", "iree",
                  "--models", str(pruned)])  # the planner's exports are tested in test_deploy.py
    result = json.loads((out / "results.json").read_text())
    assert result["floor_gflops"] > 0 and result["machine"]["threads"] >= 1
    rows = result["rows"]
    # dense, 40 %, 40 % rounded, the saved pruned model; 3 runtimes
    assert len(rows) == 4 * 3
    for r in rows:
        assert {"model", "controller", "runtime", "sparsity", "params", "flops", "p50_ms", "p90_ms", "p99_ms"} <= set(r)
        assert r["p50_ms"] <= r["p90_ms"] <= r["p99_ms"]
    dense = next(r for r in rows if r["label"] == "dense" and r["runtime"] == "iree")
    small = next(r for r in rows if r["label"] == "uniform 40%" and r["runtime"] == "iree")
    assert small["model"] == "compacted" and small["params"] < dense["params"] and small["flops"] < dense["flops"]
    assert 0.3 < small["sparsity"] < 0.5
    s = next(x for x in result["speedups"] if x["label"] == "uniform 40%" and x["runtime"] == "iree")
    assert s["flop_ratio"] == pytest.approx(dense["flops"] / small["flops"])
    saved = next(r for r in rows if r["source"].endswith("pruned_model") and r["runtime"] == "jax")
    assert saved["model"] == "compacted" and saved["params"] < dense["params"]
    assert {p["target"] for p in result["projection"]} == set(latency.TARGETS)
    assert (out / "fig1_latency.png").stat().st_size > 10_000


def test_plan_breakdown_on_a_tiny_agent(tmp_path):
    """benchmarks.plan_breakdown: the product rates at every width asked (and the agent's), the planner's parts,
    and the bound = the plan's product FLOPs at XLA's rate at the agent's width."""
    from benchmarks import plan_breakdown
    from compact_jax.tdmpc.planner import plan_flops

    cfg = TDMPCConfig.tiny()
    agent = save_agent(tmp_path / "agent", cfg, init_params(cfg.model, jax.random.key(0)), integrator="euler")
    out = tmp_path / "pb"
    result = plan_breakdown.main(["--out", str(out), "--checkpoint", str(agent), "--widths", "8", "--reps", "2"])
    assert json.loads((out / "results.json").read_text()) == json.loads(json.dumps(result))
    width = cfg.model.width("dynamics/Dense_1")
    assert [g["width"] for g in result["gemm"]] == sorted({8, width}, reverse=True)
    assert all(g["jax_gflops"] > 0 for g in result["gemm"])
    assert set(result["parts_ms"]) == {"rollout", "rollout_products_only", "terminal_value", "encode", "plan"}
    assert result["plan_flops"] == plan_flops(cfg)
    rate = next(g["jax_gflops"] for g in result["gemm"] if g["width"] == width)
    assert result["bound"]["plan_ms_at_xla_gemm_rate"] == pytest.approx(plan_flops(cfg) / rate / 1e6)


def test_planner_candidates_rates_and_breakdown_on_a_tiny_agent(tmp_path):
    """The planner rows: a search's candidates (nearest the asked sparsity, compacted, with a rounded-up twin whose
    widths are multiples), where each plan's time goes, and the control rate each model meets (p99 within the
    period), measured and projected."""
    cfg = TDMPCConfig.tiny()
    params = init_params(cfg.model, jax.random.key(0))
    agent = save_agent(tmp_path / "agent", cfg, params, integrator="euler")
    groups = find_groups(told_closed_loop_fn(TOLD(cfg.model)), params, *told_example_inputs(cfg.model))
    component = [g.kind == "component" for g in groups]
    history = {"candidates": [{"generation": g, "sparsity": s, "c": [c if k else 0.0 for k in component]}
                              for g, (s, c) in enumerate(((0.1, 0.1), (0.3, 0.35), (0.6, 0.7)))]}
    (tmp_path / "history.json").write_text(json.dumps(history))
    with pytest.raises(SystemExit, match="no search history at"):
        latency.main(["--out", str(tmp_path / "bad"), "--checkpoint", str(agent), "--candidates",
                      str(tmp_path / "missing.json")])
    for i, wrong in enumerate(([1, 2], {"candidates": {"c": 1}}, {"candidates": [{"c": [0.1], "sparsity": 0.1}]},
                               {"candidates": [{"c": history["candidates"][0]["c"]}]})):
        (tmp_path / f"wrong{i}.json").write_text(json.dumps(wrong))
        with pytest.raises(SystemExit, match="holds no search candidate"):
            latency.main(["--out", str(tmp_path / "bad"), "--checkpoint", str(agent), "--candidates",
                          str(tmp_path / f"wrong{i}.json")])
    assert not (tmp_path / "bad").exists()
    out = tmp_path / "lat"
    result = latency.main(["--out", str(out), "--checkpoint", str(agent), "--sparsities", "20", "--round-kept", "4",
                           "--plan-reps", "2", "--controllers", "plan", "--runtimes", "jax",
                           "--candidates", str(tmp_path / "history.json"), "--candidate-sparsities", "32"])
    labels = [r["label"] for r in result["rows"]]
    assert labels == ["dense", "uniform 20%", "uniform 20%, widths x4", "candidate 30%", "candidate 30%, widths x4"]
    cand, twin = (next(r for r in result["rows"] if r["label"] == lab) for lab in labels[3:])
    assert "not verified" in cand["source"] and twin["kept_rounded_to"] == 4
    assert twin["params"] >= cand["params"]  # rounding up only brings units back
    hidden = {k: w for k, w in twin["widths"].items() if not k.startswith("encoder/Dense")}
    assert all(w % 4 == 0 or w == cfg.model.width(k) for k, w in hidden.items()), hidden
    assert [b["label"] for b in result["plan_breakdown"]] == labels
    for b in result["plan_breakdown"]:
        assert set(b["fractions"]) == {"rollout_products", "rollout_elementwise", "terminal_value", "encoder",
                                       "per_iteration"} and b["parts_ms"]["plan"] > 0
    assert [c["label"] for c in result["control_rates"]] == labels
    for c in result["control_rates"]:
        fits = [hz for hz in latency.BANDS_HZ if c["p99_ms"] <= 1e3 / hz]
        assert c["rate_hz"] == (max(fits) if fits else None)
        assert set(c["projected"]) == set(latency.TARGETS)
