"""The coefficient search: search space, objective, the CMA-ES loop and its state (exact resume, bad checkpoints)
and Experiment II end to end on the shipped agent and its V (bad input of every CLI: test_cli.py)."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from compact_jax import checkpoint
from compact_jax.pruning import COUPLING, compact, find_groups
from compact_jax.search.closed_loop import told_closed_loop_fn, told_example_inputs
from compact_jax.search.cmaes import SearchConfig, run_cmaes
from compact_jax.search.boundary import CONFIRMATION_SHARES
from compact_jax.search.cache import TraceCache
from compact_jax.search.compacted import load_pruned_agent
from compact_jax.search.objective import Objective
from compact_jax.search.problem import controller_sparsity, load_problem, searched_groups
from compact_jax.search.space import SearchSpace
from compact_jax.search.state import CHECKPOINT_DIR, HISTORY_FILE
from compact_jax.tdmpc.config import TDMPCConfig
from compact_jax.tdmpc.model import TOLD, count_params, init_params
from experiments import evaluate, stability_boundary, table3

CFG = TDMPCConfig.tiny().model


@pytest.fixture(scope="module")
def groups():
    params = init_params(CFG, jax.random.key(0))
    return find_groups(told_closed_loop_fn(TOLD(CFG)), params, *told_example_inputs(CFG))


def test_space_maps_samples_into_bounds_and_leaves_other_groups_at_zero(groups):
    space = SearchSpace.of(groups, max_coefficient=0.9)
    assert all(groups[i].kind != COUPLING for i in space.searched)
    x = jax.random.normal(jax.random.key(1), (64, space.dim)) * 5
    c = np.asarray(space.coefficients(x))
    assert c.shape == (64, len(groups)) and c.min() >= 0 and c.max() <= 0.9
    others = [i for i in range(len(groups)) if i not in space.searched]
    assert others and np.all(c[:, others] == 0)
    target = np.linspace(0, 0.9, space.dim)
    np.testing.assert_allclose(np.asarray(space.coefficients(space.sample_for(target)))[list(space.searched)],
                               target, atol=1e-5)
    with pytest.raises(ValueError, match="last axis"):
        space.coefficients(jnp.zeros((3, space.dim + 1)))
    with pytest.raises(ValueError, match="coefficients in"):
        space.sample_for(np.full(space.dim, np.nan))


def test_the_policy_controller_searches_only_what_the_policy_reads(groups):
    names = searched_groups(groups, "policy")
    assert names and all(set(groups[n].components) <= {"encoder", "pi"} for n in names)
    assert len(searched_groups(groups, "plan")) > len(names)
    c = np.zeros(len(groups), np.float32)
    c[groups.index("dynamics/Dense_0")] = 0.5  # a group the policy does not read
    total, frac = controller_sparsity(groups, c, "policy")
    assert total > 0 and frac == 0.0
    with pytest.raises(ValueError, match="unknown controller"):
        searched_groups(groups, "mpc")


def _metrics(stable_fraction, ret=800.0, final_v=0.0, rise=0.0):
    sf = jnp.asarray(stable_fraction, jnp.float32)
    return {"stable_fraction": sf, "all_stable": sf >= 1.0, "final_v_mean": jnp.full_like(sf, final_v),
            "sum_increase": jnp.full_like(sf, rise), "return_mean": jnp.full_like(sf, ret)}


def test_objectives_rank_stability_first():
    target = Objective.sparsity_target(0.10, 0.11)
    s = jnp.asarray([0.105, 0.105, 0.20])
    m = _metrics([1.0, 2 / 3, 1.0])
    f = np.asarray(target.fitness(s, m))
    assert f[0] < f[1] and f[0] < f[2]  # stable in band beats unstable in band and stable off band
    assert np.asarray(target.feasible(s, m)).tolist() == [True, False, False]
    boundary = Objective.max_sparsity()
    s = jnp.asarray([0.05, 0.30, 0.60])
    f = np.asarray(boundary.fitness(s, _metrics([1.0, 1.0, 0.0], final_v=0.0)))
    assert f[1] < f[0] < f[2]  # more sparsity is better, but never at the price of stability
    with pytest.raises(ValueError, match="band"):
        Objective.sparsity_target(0.2, 0.1)


def _quadratic_evaluator(space, groups):
    """A cheap real evaluator of coefficients for the CMA loop: sparsity = mean c, stable below c = 0.5, return
    falls with c."""

    def evaluate(c):
        s = jnp.mean(c[:, jnp.asarray(space.searched)], axis=1)
        stable = jnp.where(jnp.max(c, axis=1) < 0.5, 1.0, 0.0)
        return {"sparsity": s, "aggregate": {**_metrics(stable), "return_mean": 1000.0 * (1.0 - s)}}

    return evaluate


def test_search_resumes_exactly_and_refuses_bad_checkpoints(groups, tmp_path):
    space = SearchSpace.of(groups)
    evaluate = _quadratic_evaluator(space, groups)
    objective = Objective.max_sparsity()
    c0 = np.full(space.dim, 0.1)
    full = run_cmaes(evaluate, space, objective, SearchConfig(population=8, generations=6), 3, c0,
                     checkpoint_dir=tmp_path / "a", progress=False)
    run_cmaes(evaluate, space, objective, SearchConfig(population=8, generations=3), 3, c0,
              checkpoint_dir=tmp_path / "b", progress=False)
    with pytest.raises(ValueError, match="other settings"):  # a resumed run must keep its settings
        run_cmaes(evaluate, space, objective, SearchConfig(population=8, generations=6), 4, c0,
                  checkpoint_dir=tmp_path / "b", resume=True, progress=False)
    resumed_dir = tmp_path / "c"  # a run stopped after 3 generations, resumed (extended) to 6
    run_cmaes(evaluate, space, objective, SearchConfig(population=8, generations=3), 3, c0,
              checkpoint_dir=resumed_dir, progress=False)
    resumed = run_cmaes(evaluate, space, objective, SearchConfig(population=8, generations=6), 3, c0,
                        checkpoint_dir=resumed_dir, resume=True, progress=False)
    assert resumed.generations_done == 6
    strip = lambda state: [dataclasses.replace(r, wall_s=0.0) for r in state.rows]  # noqa: E731
    assert strip(resumed) == strip(full) and resumed.best_feasible == full.best_feasible
    assert resumed.candidates == full.candidates and resumed.evaluated == full.evaluated
    assert full.best_feasible is not None and max(full.best_feasible.c) < 0.5
    assert full.rows[-1].best_feasible_sparsity > 0.1  # it climbed from the start toward the boundary
    on_disk = json.loads((tmp_path / "a" / HISTORY_FILE).read_text())
    assert on_disk == full.history() and on_disk["generations_done"] == 6

    # a well-formed checkpoint whose CMA mean is NaN is refused, not resumed into generations of NaN
    saved = resumed_dir / CHECKPOINT_DIR
    metadata = json.loads((saved / checkpoint.METADATA).read_text())
    state = checkpoint.restore(saved, "state", metadata["arrays"], check_finite=False)
    state["mean"] = np.full_like(state["mean"], np.nan)
    checkpoint.save(saved, metadata, {"state": state})
    with pytest.raises(ValueError, match="non-finite CMA-ES state"):
        run_cmaes(evaluate, space, objective, SearchConfig(population=8, generations=6), 3, c0,
                  checkpoint_dir=resumed_dir, resume=True, progress=False)
    bad_best = tmp_path / "d"  # a finite CMA state, but a saved best solution holding a NaN
    run_cmaes(evaluate, space, objective, SearchConfig(population=8, generations=2), 3, c0, checkpoint_dir=bad_best,
              progress=False)
    meta = json.loads((bad_best / CHECKPOINT_DIR / checkpoint.METADATA).read_text())
    meta["history"]["best"]["x"][0] = float("nan")
    (bad_best / CHECKPOINT_DIR / checkpoint.METADATA).write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"non-finite solution \(best\)"):
        run_cmaes(evaluate, space, objective, SearchConfig(population=8, generations=3), 3, c0,
                  checkpoint_dir=bad_best, resume=True, progress=False)
    (saved / checkpoint.METADATA).write_bytes(b"\x00garbage")
    with pytest.raises(ValueError, match="corrupt"):
        run_cmaes(evaluate, space, objective, SearchConfig(population=8, generations=6), 3, c0,
                  checkpoint_dir=resumed_dir, resume=True, progress=False)
    with pytest.raises(FileNotFoundError, match="no search checkpoint"):
        run_cmaes(evaluate, space, objective, SearchConfig(population=8, generations=6), 3, c0,
                  checkpoint_dir=tmp_path / "none", resume=True, progress=False)


def test_a_search_stops_at_its_time_budget_and_resumes_to_the_uninterrupted_result(groups, tmp_path):
    space = SearchSpace.of(groups)
    evaluate, objective, c0 = _quadratic_evaluator(space, groups), Objective.max_sparsity(), np.full(space.dim, 0.1)
    config = SearchConfig(population=8, generations=4)
    full = run_cmaes(evaluate, space, objective, config, 5, c0, progress=False)
    chunks, state = 0, None
    while state is None or state.generations_done < config.generations:  # a budget no generation fits in
        state = run_cmaes(evaluate, space, objective, config, 5, c0, checkpoint_dir=tmp_path,
                          resume=state is not None, progress=False, time_budget=1e-9)
        chunks += 1
    assert chunks == config.generations  # every call runs one generation, then stops before the next
    strip = lambda s: [dataclasses.replace(r, wall_s=0.0) for r in s.rows]  # noqa: E731
    assert strip(state) == strip(full) and state.evaluated == full.evaluated and state.best == full.best
    with pytest.raises(ValueError, match="other settings"):  # the blocks are a setting of the search
        run_cmaes(evaluate, space, objective, dataclasses.replace(config, generations=5, blocks=2), 5, c0,
                  checkpoint_dir=tmp_path, resume=True, progress=False)


class Killed(BaseException):
    """A kill -9 stand-in: nothing catches it."""


@pytest.mark.slow
def test_stability_boundary_end_to_end_on_the_shipped_agent(tmp_path, capsys, monkeypatch):
    """One tiny run of Experiment II through its CLI in two chunks (the first killed after three verdict batches of
    the work after the search, the second resumed), with the deployment rounding on (the candidates' conv channels
    rounded up to multiples of 8 before selection), and the saved pruned agent evaluated by experiments.evaluate.
    (A stop at the time budget: test_a_search_stops_at_its_time_budget... and test_cli's Unfinished test.)"""
    out = tmp_path / "boundary"
    argv = ["--out", str(out), "--preset", "tiny", "--max-verify-episodes", "4", "--sweep", "2", "--sweep-episodes",
            "2", "--round-kept", "8", "--calibration-episodes", "2", "--verdict", "tiny", "--risk", "0.9",
            "--curve-episodes", "2", "--no-progress"]
    real_get = TraceCache.get

    def killed_after_three(self, key, compute, fields=None):
        out = real_get(self, key, compute, fields)
        if self.misses == 3:
            raise Killed
        return out

    monkeypatch.setattr(TraceCache, "get", killed_after_three)
    with pytest.raises(Killed):  # a kill in the middle of the work after the search
        stability_boundary.main(argv)
    monkeypatch.undo()
    assert len(list((out / "search" / "verdicts").glob("*.npz"))) == 3
    assert sorted(p.name for p in out.iterdir()) == ["search"]  # nothing half-written: the checkpoint, the batches
    with pytest.raises(SystemExit, match=r"other settings \(\['seed'\]\)"):  # refused before any work
        stability_boundary.main([*argv, "--resume", "--seed", "1"])
    with pytest.raises(SystemExit, match=r"other settings \(\['verdict'\]\)"):  # so is another verdict
        stability_boundary.main([*argv, "--resume", "--risk", "0.8"])
    capsys.readouterr()
    result = stability_boundary.main([*argv, "--resume"])
    printed = capsys.readouterr().out
    assert "resumed: 3 finished verdict batches read back" in printed
    assert not (out / "search" / "verdicts").exists()  # done: the batches are in the results
    written = json.loads((out / "results.json").read_text())
    assert written == json.loads(json.dumps(result))  # written once, complete
    assert written["experiment"] == "stability_boundary" and written["found"] and written["criterion"] == "both"
    assert written["searched_with"] == written["verified_with"] == {"controller": "policy"}
    assert written["search"]["generations_done"] == 2 and written["search"]["blocks"] == 1
    assert written["stable_in_search"] and 0 < written["candidates"]["sparsity"][0] < 0.2
    for part in ("gate", "physical", "lyapunov"):  # each test: count, rate, Clopper-Pearson interval, decision
        r = written["confirmations"][0]["gate"] if part == "gate" else written["verification"][part]
        assert 0 <= r["k"] <= r["n"] <= 4 and r["decision"] in ("accept", "reject", None)
        lo, hi = r["interval"]
        assert 0 <= lo <= hi <= 1
    v = written["verification"]
    # the pick's first test is its confirmation; a fallback's or a probe's is on the verification stream, and its
    # confirmation on a later confirmation stream
    assert v["stream"] == ("confirmation/0" if written["kept"] == "pick" else "verification")
    assert written["confirmation"]["stream"] == f"confirmation/{written['tests_made']['confirmations'] - 1}"
    assert written["risk"] == 0.9 and v["sequential"]["test"] == "SPRT"
    d = written["confirmation"]["dense"]  # the dense loop on the confirmation's own first starts
    assert d["episodes"] >= 1 and d["physical"]["n"] == d["episodes"]
    assert written["margin"]["dense"]["kick"] >= 0 and written["margin"]["tolerance"] == 0.1
    assert set(written["boundary"]) == {"gate", "physical", "lyapunov", "gate_verified"}
    assert written["max_stable_sparsity"] == written["boundary"]["gate"] == written["sparsity"]
    assert written["tests_made"]["confirmations"] >= 1 and written["tests_made"]["tests"] >= 0
    assert written["stable"] == (written["kept"] != "dense")
    if written["stable"]:
        shares = CONFIRMATION_SHARES[:written["tests_made"]["confirmations"]]  # each attempt spends its share of α
        assert written["stated_confidence"] == pytest.approx(1 - 0.05 * sum(shares))
    curve = written["boundary_curve"]
    assert [r["alpha"] for r in curve] == [0.25, 0.5, 0.75, 1.25] and all(r["episodes"] == 2 for r in curve)
    assert {"physical", "lyapunov", "gate", "v_rejects_physical", "return_mean"} <= set(curve[0])
    assert (out / "boundary_curve.png").stat().st_size > 0
    assert [r["target"] for r in written["uniform_sweep"]] == [0.02]
    assert not written["checkpoint"].startswith("/")  # the shipped agent, relative to the working directory
    for name in ("search_progress.png", "lyapunov_dense_vs_pruned.png", "uniform_sweep.png"):
        assert (out / name).stat().st_size > 0
    assert "found (feasible in the search): yes" in printed and "boundaries: gate (confirmed)" in printed

    convs = {k: w for k, w in written["module_widths"].items() if k.startswith("encoder/Conv_")}
    assert len(convs) == 4 and all(w % 8 == 0 for w in convs.values()), convs

    cfg, small, plan = load_pruned_agent(out / "pruned_model")  # an agent checkpoint with its plan
    assert count_params(small) == written["total_params"] - written["removed_params"]
    # what is saved is the compensated controller (default: obs importance, lstsq refit), compacted
    assert written["pruning"]["compensation"] == "lstsq" and written["finetune"] == {"steps": 0}
    problem = load_problem(controller="policy", importance="obs", compensation="lstsq", calibration_episodes=2)
    c = np.asarray(plan.coefficients, np.float32)
    expected, _ = compact(problem.groups, problem.compensated(c), c)
    for a, b in zip(jax.tree.leaves(small), jax.tree.leaves(expected)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
    assert list(plan.coefficients) == pytest.approx(list(written["coefficients"].values()))

    # Table 3 of the same agent: the uniform levels pruned as the search prunes, plus the searched controller
    t3 = table3.main(["--out", str(tmp_path / "t3"), "--controller", "policy", "--sparsities", "0,2", "--episodes", "2",
                      "--calibration-episodes", "2", "--searched", str(out / "results.json")])
    rows = json.loads((tmp_path / "t3" / "table3.json").read_text())["rows"]
    assert [r["sparsity"] for r in rows] == sorted(r["sparsity"] for r in rows)
    by_source = {r["source"]: r for r in rows}
    assert sorted(by_source) == ["dense", "searched (stability_boundary)", "uniform"]
    assert by_source["dense"]["sparsity"] == 0.0 and by_source["dense"]["stable"]
    assert by_source["uniform"]["sparsity"] == pytest.approx(0.02, abs=0.002)
    searched_row = by_source["searched (stability_boundary)"]
    assert searched_row["sparsity"] == written["sparsity"] and searched_row["return_mean"] == written["return_mean"]
    assert t3["compensation"] == "lstsq"
    assert (tmp_path / "t3" / "lyapunov_by_sparsity.png").stat().st_size > 0
    assert dict(cfg.model.module_widths()) == written["module_widths"]
    evaluation = evaluate.main(["--controller", "policy", "--checkpoint", str(out / "pruned_model"),
                                "--episodes", "1", "--batch", "1", "--out", str(tmp_path / "eval"), "--no-progress"])
    assert evaluation["integrator"] == "euler"  # the env of the agent it was cut from
    assert evaluation["total_params"] == count_params(small) and 0 <= evaluation["return_mean"] <= 1000
