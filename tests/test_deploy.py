"""Deployment exports (compact_jax.deploy, tdmpc.controller, experiments.export): Threefry spelled out draws JAX's
numbers; the policy and the planner of a tiny agent round-trip through StableHLO, ONNX/onnxruntime and IREE with
parity on observations of a real env episode; unsupported ops are named; the CLI checks its input first."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from compact_jax.deploy.prng import explicit_threefry
from compact_jax.deploy.runtimes import (
    IreeTarget,
    UnsupportedOpError,
    compile_iree,
    export_onnx,
    export_stablehlo,
    load_runtime,
)
from compact_jax.envs import PendulumConfig, PendulumSwingup
from compact_jax.lyapunov.verdict import VerdictConfig
from compact_jax.tdmpc.checkpoint import save_agent
from compact_jax.tdmpc.config import TDMPCConfig
from compact_jax.tdmpc.controller import controller_step
from compact_jax.tdmpc.model import init_params
from experiments import export as export_cli

CFG = TDMPCConfig.tiny()


def _random_program(key_data):
    """Every PRNG primitive the planner uses, and a few more, inside jit and scan."""
    key = jax.random.wrap_key_data(key_data)
    a, b, c, d = jax.random.split(key, 4)

    def body(carry, k):
        return carry + jax.random.normal(k, (3,)), jax.random.uniform(k, (2,))

    total, draws = jax.lax.scan(body, jnp.zeros(3), jax.random.split(b, 4))
    pick = jax.random.categorical(c, jnp.log(jnp.arange(1.0, 6.0)))
    folded = jax.random.key_data(jax.random.fold_in(d, 7))
    return total, draws, pick, folded, jax.random.bits(a, (5,), jnp.uint8), jax.random.key_data(
        jax.vmap(lambda k: jax.random.split(k, 2))(jax.random.split(a, 3)))


def test_explicit_threefry_draws_exactly_jax_numbers_without_prng_primitives():
    kd = np.asarray(jax.random.key_data(jax.random.key(123)))
    want = jax.tree.leaves(_random_program(kd))
    got = explicit_threefry(_random_program)(kd)
    for w, g in zip(want, got, strict=True):
        assert w.dtype == g.dtype
        np.testing.assert_array_equal(np.asarray(w), np.asarray(g))
    jaxpr = str(jax.make_jaxpr(explicit_threefry(_random_program))(kd))
    assert "random_" not in jaxpr and "key<" not in jaxpr


@pytest.fixture(scope="module")
def recorded():
    """A tiny agent and 4 observations of a real (rendered MJX) episode driven by its policy."""
    params = init_params(CFG.model, jax.random.key(0))
    obs = export_cli.recorded_observations(PendulumSwingup(PendulumConfig()), CFG, params, seed=1, steps=4)
    assert obs.shape == (4, *CFG.model.obs_shape) and obs.dtype == np.uint8 and obs.std() > 0
    return params, obs


@pytest.mark.parametrize("controller", ["policy", "plan"])
def test_every_export_matches_jax_on_recorded_observations(recorded, controller):
    params, obs = recorded
    step = controller_step(CFG, params, controller)
    inputs, reference = export_cli.recorded_inputs(step, obs, seed=2)
    if controller == "plan":  # the planner state really is chained through the episode
        assert bool(inputs[0][2]) and not bool(inputs[1][2]) and np.any(inputs[2][1] != 0)
    exported = export_stablehlo(step.fn, *inputs[0])
    runners = {
        "stablehlo": load_runtime("jax", jax.export.deserialize(exported.serialize()).call),
        "onnxruntime": load_runtime("onnxruntime", export_onnx(step.fn, *inputs[0], input_names=step.input_names,
                                                               output_names=step.output_names), threads=2),
        "iree": load_runtime("iree", compile_iree(exported), threads=1),
    }
    for name, run in runners.items():
        outputs = [run(*x) for x in inputs]
        assert export_cli.max_difference(reference, outputs) <= 1e-5, name
        assert [o.dtype for o in outputs[0]] == [r.dtype for r in reference[0]], name


def test_an_op_a_format_cannot_express_is_named():
    x = np.eye(3, dtype=np.float32)
    with pytest.raises(UnsupportedOpError, match="pure_callback"):
        export_onnx(lambda v: jax.pure_callback(np.sin, jax.ShapeDtypeStruct(v.shape, v.dtype), v), x)
    with pytest.raises(UnsupportedOpError, match=r"stablehlo\.custom_call \(lapack"):
        compile_iree(export_stablehlo(lambda v: jnp.linalg.eigh(v)[0], x))


def test_iree_cross_compiles_for_aarch64():
    exported = export_stablehlo(lambda v: jnp.tanh(v @ v), np.ones((4, 4), np.float32))
    vmfb = compile_iree(exported, IreeTarget.raspberry_pi_5())
    assert b"embedded-elf-arm_64" in vmfb and b"embedded-elf-x86_64" not in vmfb


def test_cli_exports_a_saved_agent_and_rejects_bad_input(tmp_path, capsys):
    agent = save_agent(tmp_path / "agent", CFG, init_params(CFG.model, jax.random.key(3)), integrator="euler")
    with pytest.raises(SystemExit, match="no TD-MPC checkpoint at"):
        export_cli.main(["--model", str(tmp_path / "missing"), "--out", str(tmp_path / "o1")])
    with pytest.raises(SystemExit, match="--steps"):
        export_cli.main(["--model", str(agent), "--out", str(tmp_path / "o2"), "--steps", "0"])
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o2").exists()
    out = tmp_path / "export"  # every format of both controllers is checked above; here the CLI's own work
    export_cli.main(["--model", str(agent), "--out", str(out), "--controller", "plan", "--steps", "2",
                     "--formats", "stablehlo"])
    result = json.loads((out / "results.json").read_text())
    assert result["integrator"] == "euler" and result["sparsity"] == pytest.approx(0.0)
    stablehlo = result["formats"]["stablehlo"]
    assert stablehlo["parity_ok"] and stablehlo["steps_over_tolerance"] == 0 and Path(stablehlo["path"]).is_file()
    assert list(stablehlo["max_abs_difference_by_output"]) == ["action", "next_mean", "next_first"]
    values = result["value_parity"]  # the planner's Eq. 6 alone, the same program: no difference, same elites
    assert values["sequences"] == CFG.planner.num_samples + CFG.planner.num_pi_trajs and values["observations"] == 2
    assert values["formats"]["stablehlo"]["max_abs_difference"] == 0.0
    assert values["formats"]["stablehlo"]["elite_set_differs"] == 0 and values["elite_boundary_gap"]["min"] >= 0
    scale = values["rounding_scale"]  # JAX's own values under weight nudges: the scale draws are calibrated on
    assert scale["steps"] == list(export_cli.DRAW_STEPS) and len(scale["max_relative_difference"]) == len(scale["steps"])
    assert all(d >= 0 for d in scale["max_relative_difference"])  # 0 here: TD-MPC's init zeroes the reward/Q heads
    assert [i["name"] for i in result["inputs"]] == ["obs", "mean", "first", "key"]
    recorded = np.load(out / "recorded.npz")
    assert recorded["input_obs"].shape == (2, *CFG.model.obs_shape) and recorded["jax_action"].shape == (2, 1)
    assert "stablehlo" in capsys.readouterr().out


def test_an_exported_controller_runs_the_closed_loop_beside_jax(tmp_path, capsys, monkeypatch):
    """``--closed-loop-episodes``: the exported step drives the real env through verdict episodes (the shipped
    policy and its V); the StableHLO artifact is the program JAX runs, so its actions never part from JAX's and
    every per-episode verdict and return is the same."""
    out = tmp_path / "loop"
    argv = ["--out", str(out), "--controller", "policy", "--steps", "2", "--formats", "stablehlo",
            "--closed-loop-episodes", "1", "--verdict", "tiny", "--no-progress", "--rounding-control"]
    export_cli.main(argv)
    loop = json.loads((out / "results.json").read_text())["closed_loop"]
    assert loop["episodes"] == 1 and loop["verdict"]["hold_steps"] == VerdictConfig.tiny().hold_steps
    row = loop["formats"]["stablehlo"]
    assert row["ok"] and row["verdict_differs"] == 0 and row["never_part"] == 1
    assert row["return_mean"] == loop["jax"]["return_mean"] > 0 and row["return_relative_difference"] == 0.0
    printed = capsys.readouterr().out
    assert "closed loop, 1 fresh verdict episodes" in printed and loop["episodes_read_back"] == 0
    # --rounding-control: JAX with its weights one step up runs the same episode, reported apart (not judged); a
    # rounding-size change, so its actions are not JAX's
    control = loop["rounding_control"]
    assert "one float32 step" in control["what"] and "ok" not in control and "jax_one_ulp" in printed
    assert control["never_part"] == 0 or control["max_action_difference_before_parting"] > 0
    # a start whose first draws differ is replayed on both sides with 4 more rounding draws each (on this CPU the
    # control does flip the tiny verdict's episode); it counts as a difference only where the rates do
    assert row["first_draw_verdict_differs"] == 0 and loop["verdict_draws"] == 5
    flips = control["differing_episodes"]
    assert control["first_draw_verdict_differs"] == len(flips) <= 1
    for d in flips:
        c = d["draws"]
        assert c["jax"]["draws"] == c["runtime"]["draws"] == 5 and set(c["p"]) == {"certified", "settled"}
        assert c["differs"] == (min(c["p"].values()) < 0.025) and "rounding draws a side" in printed
        assert (d["jax"]["certified"], d["jax"]["settled"]) != (d["runtime"]["certified"], d["runtime"]["settled"])
    assert control["verdict_differs"] == sum(d["draws"]["differs"] for d in flips)
    # every finished episode is on disk: --resume reads all back (bit for bit) instead of running them
    stored = 3 + 2 * 4 * len(flips)
    assert len(list((out / export_cli.CLOSED_LOOP_CACHE).glob("*.npz"))) == stored
    export_cli.main([*argv, "--resume"])
    again = json.loads((out / "results.json").read_text())["closed_loop"]
    assert (f"resumed: {stored} finished closed-loop episodes" in capsys.readouterr().out
            and again.pop("episodes_read_back") == stored)
    loop.pop("episodes_read_back")
    assert again == loop
    # the replays themselves, whatever this CPU's rounding flips: every first draw called a flip, so every side
    # replays the start with 4 rounding draws; the StableHLO artifact of each draw is JAX's program of the same
    # weights, so its draws are JAX's, verdict for verdict, and the rates cannot differ
    monkeypatch.setattr(export_cli, "verdicts_differ", lambda a, b: np.ones(np.shape(a["certified"]), bool))
    forced = tmp_path / "forced"
    export_cli.main([*argv[2:], "--out", str(forced)])
    loop = json.loads((forced / "results.json").read_text())["closed_loop"]
    (d,) = loop["formats"]["stablehlo"]["differing_episodes"]
    assert d["draws"]["jax"] == d["draws"]["runtime"] and d["draws"]["jax"]["draws"] == 5
    assert d["draws"]["p"] == {"certified": 1.0, "settled": 1.0} and not d["draws"]["differs"]
    # whether the draws sample rounding: where each later draw's actions part from its side's first draw's, beside
    # where the sides part (here never), and every draw's return
    replays = d["replays"]
    assert replays["sides_part"] is None and len(replays["part_from_first_draw"]["jax"]) == 4
    assert replays["part_from_first_draw"]["jax"] == replays["part_from_first_draw"]["runtime"]
    assert replays["returns"]["jax"] == replays["returns"]["runtime"] and len(replays["returns"]["jax"]) == 5
    assert replays["returns"]["jax"][0] == loop["jax"]["return_mean"]
    assert loop["formats"]["stablehlo"]["first_draw_verdict_differs"] == 1 and loop["formats"]["stablehlo"]["ok"]
    assert loop["rounding_control"]["differing_episodes"][0]["draws"]["jax"] == d["draws"]["jax"]
    assert len(list((forced / export_cli.CLOSED_LOOP_CACHE).glob("*.npz"))) == 3 + 3 * 4  # JAX, StableHLO, control
    with pytest.raises(SystemExit, match="--planner needs --controller plan"):
        export_cli.main(["--out", str(tmp_path / "bad"), "--planner", "light"])
    assert not (tmp_path / "bad").exists()


def test_the_rounding_control_moves_every_nonzero_weight_one_step_up():
    """``nudged_params`` (``--rounding-control``): one float32 step up, exact zeros (a pruned unit's LayerNorm
    scale) and non-float leaves unchanged; with a generator (the closed loop's rounding draws) up or down at
    random."""
    params = {"w": np.array([1.0, -2.0, 5.0], np.float32), "b": {"c": np.array([3e-8], np.float32)},
              "scale": np.array([0.0, 0.5], np.float32), "steps": np.array([3], np.int32)}
    nudged = export_cli.nudged_params(params)
    for n, p in ((nudged["w"], params["w"]), (nudged["b"]["c"], params["b"]["c"])):
        assert np.all(n > p) and np.all(n - p <= np.abs(np.spacing(p)))  # one step up
    assert nudged["scale"][0] == 0.0 and nudged["scale"][1] > 0.5  # a pruned unit's zero scale stays zero
    assert nudged["steps"].dtype == np.int32 and nudged["steps"][0] == 3
    # a closed-loop draw: each weight one step up or down at random, the same for the same seed
    w = np.concatenate([np.linspace(-3.0, 3.0, 1000), [0.0]]).astype(np.float32)
    draw = export_cli.nudged_params({"w": w, "scale": params["scale"]}, np.random.default_rng([0, 1]))
    moved = draw["w"][w != 0]
    assert np.all(moved != w[w != 0]) and np.all(np.nextafter(moved, w[w != 0]) == w[w != 0])  # one step away
    assert 400 < np.sum(moved > w[w != 0]) < 600 and np.all(draw["w"][w == 0] == 0) and draw["scale"][0] == 0.0
    again = export_cli.nudged_params({"w": w, "scale": params["scale"]}, np.random.default_rng([0, 1]))["w"]
    assert np.array_equal(again, draw["w"])
    other = export_cli.nudged_params({"w": w, "scale": params["scale"]}, np.random.default_rng([0, 2]))["w"]
    assert not np.array_equal(other, draw["w"])


def test_a_draw_nudges_every_weight_the_steps_asked_and_never_onto_zero():
    """``nudged_params(..., steps)``: each non-zero weight exactly ``steps`` float32 steps away, in one direction;
    a weight whose steps towards zero would reach it stops short (a zero marks a pruned unit)."""
    tiny = np.float32(np.finfo(np.float32).smallest_subnormal)
    w = np.concatenate([np.linspace(-3.0, 3.0, 500), [0.0, tiny, -tiny, 3 * tiny]]).astype(np.float32)
    for steps in (1, 4, 16):
        moved = export_cli.nudged_params({"w": w}, np.random.default_rng([3, steps]), steps)["w"]
        assert np.all(moved[w == 0] == 0) and np.all(moved[w != 0] != 0) and np.all(np.sign(moved) == np.sign(w))
        big = np.abs(w) > 1e-30
        walk = moved[big]
        for _ in range(steps):  # back the same number of steps towards the original: exactly it
            walk = np.nextafter(walk, w[big])
        assert np.array_equal(walk, w[big]) and np.all(moved[big] != w[big])
        assert 150 < np.sum(moved[big] > w[big]) < 350  # up or down at random
    assert np.array_equal(export_cli.nudged_params({"w": w}, np.random.default_rng([3, 4]), 4)["w"],
                          export_cli.nudged_params({"w": w}, np.random.default_rng([3, 4]), 4)["w"])


def test_draw_steps_are_the_fewest_that_move_the_values_as_far_as_the_farthest_format():
    """``calibrated_draw_steps``: a closed-loop draw perturbs the planner as much as the export's own rounding —
    the fewest nudge whose JAX values move at least as far as the farthest format's; capped at the largest; one
    step without values (the policy)."""
    scale = {"steps": [1, 2, 4, 8, 16], "max_relative_difference": [1e-6, 1.3e-6, 1.6e-6, 2.5e-6, 4e-6]}
    values = {"rounding_scale": scale, "formats": {"onnx": {"max_relative_difference": 1.2e-6},
                                                   "iree": {"max_relative_difference": 2.1e-6}}}
    assert export_cli.calibrated_draw_steps(values) == 8
    values["formats"]["iree"]["max_relative_difference"] = 9e-7
    assert export_cli.calibrated_draw_steps(values) == 2  # ONNX Runtime is then the farthest
    values["formats"]["iree"]["max_relative_difference"] = 1e-4
    assert export_cli.calibrated_draw_steps(values) == 16
    assert export_cli.calibrated_draw_steps(None) == 1


def test_a_closed_loop_verdict_flip_says_which_part_failed_on_each_side():
    """``verdict_differences``: only the episodes whose verdict differs are listed, each side with the tests it
    failed and V's largest rise beside τ (the verdicts are ``episode_verdict`` of verdict traces: a V that climbs
    past τ on one runtime's trajectory and stays under it on the other's)."""
    from compact_jax.lyapunov.metrics import StabilityCriteria
    from compact_jax.lyapunov.verdict import PhysicalCriteria, VerdictConfig, episode_verdict

    verdict = VerdictConfig.tiny()
    task, criteria = 20, StabilityCriteria(band=0.5, final=0.5, rise_tol=1.0, hold=5)
    trunk, lb = verdict.trunk_length(task), verdict.branch_steps
    t = np.arange(trunk + 1, dtype=np.float32)
    v = np.tile(np.maximum(4.0 - 0.5 * t, 0.1), (3, 1))
    v[1, 3] += 1.6  # 4.1 after 3.0: a rise of 1.1 above its running minimum, past tau = 1
    v[2, 3] += 0.9  # 3.4 after 3.0: a rise of 0.4, under tau
    trace = {"v": v, "angle": np.zeros_like(v), "velocity": np.zeros_like(v), "reward": np.ones((3, trunk)),
             "invalid": np.zeros((3, trunk), bool), "branch_v": np.full((3, 3, lb + 1), 0.1),
             "branch_angle": np.zeros((3, 3, lb + 1)), "branch_velocity": np.zeros((3, 3, lb + 1)),
             "branch_reward": np.ones((3, 3, lb)), "branch_invalid": np.zeros((3, 3, lb), bool)}
    trace["branch_angle"][:, :, 1:6] = np.radians(3.0)  # each push moves the pole 3° for a few steps

    def judged(rows):
        j = episode_verdict({k: x[rows] for k, x in trace.items()}, criteria, PhysicalCriteria(), verdict, task)
        return {**j, "certified": j["gate"], "settled": j["physical"]}

    jax_side, runtime = judged([0, 2, 2]), judged([0, 1, 2])
    assert jax_side["certified"].tolist() == [True, True, True] and runtime["certified"].tolist() == [True, False, True]
    flips = export_cli.verdict_differences(jax_side, runtime, criteria.rise_tol, trunk + 1 - verdict.hold_steps)
    assert [d["episode"] for d in flips] == [1]
    (flip,) = flips
    assert flip["jax"] == {"certified": True, "settled": True, "failed": [], "max_rise": pytest.approx(0.4),
                           "violations": 0, "settle_step": 7}  # 4 - 0.5 t is in the band (<= 0.5) from t = 7 on
    assert flip["runtime"]["failed"] == ["v_held"] and flip["runtime"]["max_rise"] == pytest.approx(1.1)
    assert flip["runtime"]["settled"] and flip["runtime"]["violations"] == 1 and flip["settle_by"] == task + 1
    assert flip["rise_tol"] == 1.0 and export_cli.verdict_differences(jax_side, jax_side, 1.0, 21) == []


def test_replayed_draws_are_a_difference_only_where_the_rates_differ():
    """``draws_differ``: the replayed draws of a start whose first draws differ, counted per side and compared by
    Fisher's exact test — consistent against never is a difference, a coin toss on both sides is not; and
    ``--verdict-draws`` must be able to show one (``fewest_draws``: 5 at 95 %, Bonferroni over the two rates)."""
    always, never = np.ones(5, bool), np.zeros(5, bool)
    broken = export_cli.draws_differ({"certified": always, "settled": always},
                                     {"certified": never, "settled": always}, 0.95)
    assert broken["differs"] and broken["p"]["certified"] < 0.01 and broken["p"]["settled"] == 1.0
    assert broken["jax"] == {"draws": 5, "certified": 5, "settled": 5} and broken["runtime"]["certified"] == 0
    toss = np.array([1, 0, 1, 0, 1], bool)
    same = export_cli.draws_differ({"certified": toss, "settled": always},
                                   {"certified": ~toss, "settled": always}, 0.95)
    assert not same["differs"] and same["jax"]["certified"] == 3 and same["runtime"]["certified"] == 2
    assert export_cli.fewest_draws(0.95) == 5 and export_cli.fewest_draws(0.9) == 4
