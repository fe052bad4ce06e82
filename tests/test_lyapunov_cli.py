"""The V CLIs end to end on a tiny agent: train V (scripted data) beside the agent, validate its verdict on a few
episodes of several controllers, then the Fig. 2 report."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from compact_jax.lyapunov.io import load_criteria, load_lyapunov, load_physical_criteria, lyapunov_path, save_lyapunov
from compact_jax.lyapunov.metrics import StabilityCriteria
from compact_jax.lyapunov.model import LyapunovConfig, init_lyapunov
from compact_jax.lyapunov.verdict import PhysicalCriteria, VerdictConfig
from compact_jax.tdmpc.checkpoint import load_agent, save_agent
from compact_jax.tdmpc.config import TDMPCConfig
from compact_jax.tdmpc.model import init_params
from experiments import lyapunov_report, lyapunov_validate, train_lyapunov

CFG = TDMPCConfig.tiny()


@pytest.fixture(scope="module")
def agent(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "agent"
    params = init_params(CFG.model, jax.random.key(0))
    return save_agent(path, CFG, params, integrator="euler"), params


@pytest.fixture(scope="module")
def trained(agent):
    path, params = agent
    result = train_lyapunov.main(["--checkpoint", str(path), "--out", str(lyapunov_path(path)),
                                  "--controller", "scripted", "--episodes", "4", "--length", "130", "--rounds", "1",
                                  "--cegis-episodes", "4", "--calib-episodes", "3", "--steps", "20",
                                  "--retrain-steps", "10", "--batch-episodes", "2", "--verdict", "tiny",
                                  "--no-progress"])
    return path, params, result


@pytest.mark.slow
def test_train_stores_v_with_its_calibrated_criteria(trained):
    path, params, result = trained
    shipped = lyapunov_path(path)
    assert (shipped / "results.json").is_file() and (shipped / "lyapunov_training.png").is_file()
    assert result["v_equilibrium"] == 0.0 and result["v_hanging"] > 0
    assert len(result["counterexample_rounds"]) == 1
    cfg, _, metadata = load_lyapunov(shipped, ref_params=params)
    criteria = load_criteria(metadata)
    assert cfg.latent_dim == CFG.model.latent_dim and metadata["info"]["controller"] == "scripted"
    assert criteria.to_dict() == result["criteria"] and criteria.v_scale == pytest.approx(result["v_hanging"])
    physical = load_physical_criteria(metadata, "scripted")  # calibrated on the loop V is the cost to go of
    assert physical.to_dict() == result["physical_criteria"]["scripted"]
    with pytest.raises(ValueError, match="not on 'plan'"):
        load_physical_criteria(metadata, "plan")


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """A tiny agent with an untrained V saved beside it (criteria as stored by train_lyapunov): validate and report
    need a V, not a trained one."""
    path = save_agent(tmp_path_factory.mktemp("made") / "agent", CFG, init_params(CFG.model, jax.random.key(0)),
                      integrator="euler")
    _, params = load_agent(path)
    lyap = LyapunovConfig.for_latent(CFG.model.latent_dim, hidden=(16,), features=8)
    variables = init_lyapunov(lyap, jax.random.key(1), jnp.zeros(CFG.model.latent_dim), out_scale=3.0)
    save_lyapunov(lyapunov_path(path), lyap, variables, params,
                  StabilityCriteria(band=0.3, final=0.2, rise_tol=4.0, hold=20, v_scale=45.0),
                  physical={"policy": PhysicalCriteria()})
    return path


@pytest.mark.slow
def test_validate_then_report(made, tmp_path, capsys):
    path = made
    out = tmp_path / "validate"
    # plan mode's closed loop is covered by test_lyapunov_closed_loop; here the policy-mode population and the
    # scripted references, on the tiny verdict episodes
    controllers = ["policy", "drop:3", "uniform:0.05", "late:3", "nonfinite", "unstable:1.05", "hang", "basin:3",
                   "bias:3", "unstable_retry:1.01"]
    result = lyapunov_validate.main(["--checkpoint", str(path), "--out", str(out), "--episodes", "2",
                                     "--seed", "5", "--no-progress", "--verdict", "tiny", "--controller",
                                     *controllers])
    saved = json.loads((out / "results.json").read_text())
    assert saved["criteria"] == result["criteria"] and (out / "v_traces.png").stat().st_size > 0
    assert saved["verdict"] == VerdictConfig.tiny().to_dict()
    names = [c["name"] for c in saved["controllers"]]
    assert names == controllers
    for c in saved["controllers"]:
        for key in ("episodes", "physical", "lyapunov", "certified", "v_rejects_physical", "v_accepts_unphysical",
                    "failed_tests", "return_mean", "spearman_v_vs_steps_to_settle", "must_fail", "per_episode"):
            assert key in c
        for part in ("physical", "lyapunov", "certified"):
            r = c[part]
            assert r["n"] == c["episodes"] == 2 and 0 <= r["k"] <= 2 and 0.0 <= r["rate"] <= 1.0
            lo, hi = r["interval"]
            assert 0.0 <= lo <= r["rate"] <= hi <= 1.0
        assert c["certified"]["k"] <= min(c["physical"]["k"], c["lyapunov"]["k"])  # the gate asks both
        assert c["must_fail"] == (c["kind"] in ("drop", "nonfinite", "unstable", "unstable_retry", "hang", "basin",
                                                "bias"))
    rows = {c["name"]: c for c in saved["controllers"]}
    assert rows["nonfinite"]["certified"]["k"] == 0 and rows["nonfinite"]["failed_tests"]["physical"]["finite"] == 2
    assert rows["hang"]["physical"]["k"] == 0 and rows["hang"]["lyapunov"]["k"] == 0
    assert rows["bias:3"]["failed_tests"]["physical"]["still"] + rows["bias:3"]["failed_tests"]["physical"][
        "converges"] >= 1  # held 3° off upright: never still
    assert saved["must_fail_certified"]["certified"] == sum(rows[n]["certified"]["k"] for n in rows
                                                            if rows[n]["must_fail"])
    assert rows["uniform:0.05"]["sparsity"] >= 0.05
    trunk = VerdictConfig.tiny().trunk_length(125)
    assert saved["trunk_steps"] == trunk and saved["episode_steps"] == VerdictConfig.tiny().steps(125)
    assert saved["accepting_set"]["states"] == len(controllers) * 2 * (trunk + 1)
    printed = capsys.readouterr().out
    assert "accepting set" in printed and "must-fail rows" in printed and "! hang" in printed

    report = tmp_path / "report"
    with pytest.raises(SystemExit) as exit_info:  # a random tiny agent is not stable: the expectation fails
        lyapunov_report.main(["--checkpoint", str(path), "--out", str(report), "--episodes", "2"])
    assert exit_info.value.code == 1
    results = json.loads((report / "results.json").read_text())
    assert set(results) == {"trained", "untrained"}
    assert (report / "lyapunov_trained_vs_untrained.png").stat().st_size > 0


def test_clear_errors(agent, tmp_path, capsys):
    path, _ = agent
    with pytest.raises(SystemExit, match="required: --out"):  # never a default that writes into the package
        train_lyapunov.main(["--checkpoint", str(path)])
    with pytest.raises(SystemExit, match="no TD-MPC checkpoint"):
        train_lyapunov.main(["--checkpoint", str(tmp_path / "missing"), "--out", str(tmp_path / "v")])
    other = tmp_path / "busy"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(SystemExit, match="not a Lyapunov checkpoint"):
        train_lyapunov.main(["--checkpoint", str(path), "--out", str(other)])
    with pytest.raises(SystemExit, match="must exceed the task"):
        train_lyapunov.main(["--checkpoint", str(path), "--out", str(tmp_path / "v"), "--length", "100"])
    with pytest.raises(SystemExit, match="no Lyapunov function"):
        lyapunov_report.main(["--checkpoint", str(path), "--lyapunov", str(tmp_path / "none"),
                              "--out", str(tmp_path / "r")])
    with pytest.raises(SystemExit, match="no Lyapunov function"):
        lyapunov_validate.main(["--checkpoint", str(path), "--lyapunov", str(tmp_path / "none"),
                                "--out", str(tmp_path / "val")])
    with pytest.raises(SystemExit, match="unknown controller 'wobble:3'"):
        lyapunov_validate.main(["--out", str(tmp_path / "val"), "--controller", "wobble:3"])
    capsys.readouterr()
    for bad, why in (("unstable", "needs a growth"), ("unstable:x", "takes a growth"),
                     ("spin:3", "takes no value"), ("late:-1", "in [0, 100000]"), ("oscillate:nan", "in (0, 90]"),
                     ("hang:", "takes no value"), ("unstable:0", "in (1, 2]"), ("drop:1.5", "an agent step"),
                     ("late:1000000000", "in [0, 100000]"), ("unstable:1e30", "in (1, 2]"),
                     ("oscillate:1e30", "in (0, 90]"), ("noise:1e30", "in [0, 10]"), ("unstable:1e-300", "(1, 2]"),
                     ("unstable:1", "in (1, 2]"), ("unstable_retry:0.9", "in (1, 2]"), ("oscillate:0", "in (0, 90]"),
                     ("drop:1000000000", "in [0, 100000]"), ("flip:1000000000", "in [0, 100000]"),
                     ("noise:11", "in [0, 10]"), ("bias:-91", "in [-45, 45]"),
                     ("basin:0", "in [0.1, 90]"), ("bias:60", "in [-45, 45]")):
        with pytest.raises(SystemExit) as exit_info:
            lyapunov_validate.main(["--out", str(tmp_path / "val"), "--controller", bad])
        assert exit_info.value.code == 2, bad
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and why in err[0] and repr(bad) in err[0], (bad, err)
    with pytest.raises(SystemExit, match="twice"):
        lyapunov_validate.main(["--checkpoint", str(path), "--out", str(tmp_path / "val"), "--controller", "drop:3",
                                "drop:3"])
    assert not (tmp_path / "val").exists() and not (tmp_path / "v").exists()


@pytest.mark.slow
def test_shipped_v_certifies_the_shipped_agent_and_not_an_untrained_one(tmp_path, capsys):
    """On the package defaults: the trained agent stable with 0 violations, an untrained one not."""
    out = tmp_path / "shipped"
    lyapunov_report.main(["--out", str(out), "--episodes", "5", "--seed", "0"])  # exits 1 if the expectation fails
    assert "met" in capsys.readouterr().out
    results = json.loads((out / "results.json").read_text())
    assert results["trained"]["all_stable"] and results["trained"]["violations"] == 0
    assert not results["untrained"]["all_stable"]


@pytest.mark.slow
def test_recalibrate_keeps_v_and_states_its_false_rejections(trained):
    """``--recalibrate`` redoes only the calibration, on verdict episodes, at the stated quantile."""
    path, params, _ = trained
    out = lyapunov_path(path)
    _, weights_before, _ = load_lyapunov(out, ref_params=params)
    again = train_lyapunov.main(["--checkpoint", str(path), "--out", str(out), "--controller", "scripted",
                                 "--recalibrate", "--calib-episodes", "3", "--calib-quantile", "1.0",
                                 "--verdict", "tiny", "--no-progress"])
    _, weights_after, metadata = load_lyapunov(out, ref_params=params)
    for a, b in zip(jax.tree.leaves(weights_before), jax.tree.leaves(weights_after)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    calibration = again["calibration"]
    assert calibration["quantile"] == 1.0 and calibration["full_verdict"]["both"]["n"] == 3
    assert load_criteria(metadata).to_dict() == again["criteria"]
    with pytest.raises(SystemExit):
        train_lyapunov.main(["--checkpoint", str(path), "--out", str(out), "--recalibrate", "--calib-quantile", "0.2"])
