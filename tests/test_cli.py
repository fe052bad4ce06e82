"""Every command in experiments/ and benchmarks/ answers bad input the same way (experiments/cli.py): one line
``error: ...`` naming the problem, exit status 2, no traceback, nothing written — and before any expensive work,
which is why this whole matrix runs in seconds."""

import importlib
import json
import re
import subprocess
import sys

import pytest

from compact_jax.tdmpc.checkpoint import default_checkpoint_path

EXPERIMENTS = ["component_sensitivity", "evaluate", "export", "finetune", "lyapunov_report", "pruning_groups",
               "return_bound", "sparsity_target", "stability_boundary", "table3", "train_lyapunov", "train_tdmpc"]
BENCHMARKS = ["agent_speed", "compensation_speed", "env_throughput", "latency", "lyapunov_speed", "plan_breakdown",
              "search_throughput", "torch_reference", "update_speed"]
COMMANDS = [f"experiments.{name}" for name in EXPERIMENTS] + [f"benchmarks.{name}" for name in BENCHMARKS]
WITH_CHECKPOINT = ["experiments.component_sensitivity", "experiments.evaluate", "experiments.lyapunov_report",
                   "experiments.pruning_groups", "experiments.sparsity_target", "experiments.stability_boundary",
                   "experiments.table3", "experiments.train_lyapunov", "benchmarks.latency",
                   "benchmarks.search_throughput", "benchmarks.compensation_speed", "benchmarks.plan_breakdown"]
AGENT_ARGS = {"experiments.evaluate": ["--controller", "policy"]}  # the default controller needs no agent


def _refused(capsys, command: str, argv: list[str], message: str) -> None:
    with pytest.raises(SystemExit) as exit_info:
        importlib.import_module(command).main(argv)
    assert exit_info.value.code == 2, (command, argv)
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and re.search(message, err[0]), (command, argv, err)


@pytest.mark.parametrize("command", COMMANDS)
def test_out_is_required_and_checked_first(command, tmp_path, capsys):
    _refused(capsys, command, [], "required: --out")
    a_file = tmp_path / "a_file"
    a_file.write_text("keep")
    _refused(capsys, command, ["--out", str(a_file)], "exists and is not a directory")
    _refused(capsys, command, ["--out", str(a_file / "sub")], "cannot be created")
    assert a_file.read_text() == "keep" and sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


@pytest.mark.parametrize("command", WITH_CHECKPOINT)
def test_missing_and_corrupt_checkpoints(command, tmp_path, capsys):
    out = tmp_path / "out"
    extra = AGENT_ARGS.get(command, [])
    _refused(capsys, command, ["--out", str(out), "--checkpoint", str(tmp_path / "missing"), *extra],
             "no TD-MPC checkpoint")
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "metadata.json").write_text("{not json")
    _refused(capsys, command, ["--out", str(out), "--checkpoint", str(corrupt), *extra], "corrupt")
    assert not out.exists()


@pytest.mark.parametrize("command, argv, message", [
    # an agent runs in the env it was trained on (the shipped one: RK4)
    ("experiments.evaluate", ["--controller", "policy", "--integrator", "euler"], "trained with the rk4"),
    ("experiments.lyapunov_report", ["--integrator", "euler"], "trained with the rk4"),
    ("experiments.stability_boundary", ["--integrator", "euler"], "trained with the rk4"),
    ("experiments.train_lyapunov", ["--integrator", "euler"], "trained with the rk4"),
    ("experiments.lyapunov_report", ["--lyapunov", "CORRUPT"], "corrupt"),
    ("experiments.stability_boundary", ["--lyapunov", "CORRUPT"], "corrupt"),
    ("experiments.stability_boundary", ["--resume"], "no search checkpoint"),  # before the 72 s sweep
    ("experiments.stability_boundary", ["--population", "2"], "population must be >= 4"),
    ("experiments.stability_boundary", ["--sweep", "5,abc"], "comma-separated"),
    ("experiments.stability_boundary", ["--initial-coefficient", "2"], "--initial-coefficient"),
    ("experiments.stability_boundary", ["--round-kept", "8", "--round-groups", "nothing*"], "no group matches"),
    ("experiments.stability_boundary", ["--round-kept", "0"], "--round-kept: must be >= 1"),
    ("experiments.stability_boundary", ["--latency-budget-ms", "1"], "needs --latency-model"),
    ("experiments.stability_boundary", ["--latency-budget-ms", "-1", "--latency-model", "MISSING"], "must be > 0"),
    ("experiments.sparsity_target", ["--latency-budget-ms", "1", "--latency-model", "MISSING"], "no latency model"),
    ("experiments.sparsity_target", ["--latency-model", "MISSING"], "needs --latency-budget-ms"),
    ("experiments.stability_boundary", ["--importance", "magic"], "invalid choice: 'magic'"),
    ("experiments.stability_boundary", ["--compensation", "median"], "invalid choice: 'median'"),
    ("experiments.stability_boundary", ["--finetune-steps", "-1"], "--finetune-steps: must be >= 0"),
    ("experiments.stability_boundary", ["--rounds", "2"], "--rounds > 1 .* --finetune-steps"),
    ("experiments.stability_boundary", ["--ridge", "-1"], "--ridge must be >= 0"),
    ("experiments.sparsity_target", ["--finetune-steps", "10", "--finetune-lr", "0"], "learning_rate must be > 0"),
    ("experiments.sparsity_target", ["--target", "nan"], "band"),
    ("experiments.finetune", [], "--model is required"),
    ("experiments.finetune", ["--model", "MISSING"], "no pruned agent there"),
    ("experiments.finetune", ["--model", "SHIPPED"], "without a pruning plan"),
    ("experiments.finetune", ["--model", "MISSING", "--steps", "0"], "--steps: must be >= 1"),
    ("experiments.component_sensitivity", ["--coefficients", "0.5,1.5"], "--coefficients"),
    ("experiments.component_sensitivity", ["--compensations", "none,median"], "--compensations"),
    ("experiments.component_sensitivity", ["--importance", "magic"], "invalid choice: 'magic'"),
    ("experiments.stability_boundary", ["--time-budget", "0"], "--time-budget must be > 0"),
    ("experiments.sparsity_target", ["--preset", "tiny", "--blocks", "8"], "--blocks 8 exceeds the population 4"),
    ("experiments.table3", ["--groups", "nothing*"], "match none of the searched groups"),
    ("experiments.table3", ["--sparsities", "150"], r"--sparsities percentages must be in \[0, 100\)"),
    ("experiments.table3", ["--controller", "policy", "--sparsities", "40"], "above --max-coefficient|can remove|out of reach"),
    ("experiments.table3", ["--searched", "MISSING"], "--searched: no results file"),
    ("experiments.table3", ["--sparsities", "0"], "at least one level above 0"),
    ("experiments.stability_boundary", ["--planner", "light"], "need --controller plan"),
    ("experiments.sparsity_target", ["--target", "0.9", "--preset", "tiny"], "out of reach|above --max-coefficient"),
    ("experiments.evaluate", ["--episodes", "0"], "--episodes: must be >= 1"),
    ("experiments.evaluate", ["--controller", "mpc"], "invalid choice"),
    ("experiments.train_tdmpc", ["--steps", "-3"], "steps must be >= 1"),
    ("experiments.train_tdmpc", ["--resume"], "no training checkpoint"),
    ("experiments.train_lyapunov", ["--episodes", "1"], "--episodes: must be >= 2"),
    ("experiments.return_bound", ["--samples", "10"], "--samples: must be >= 100"),
    ("experiments.return_bound", ["--compare", "MISSING"], "no such file"),
    ("benchmarks.env_throughput", ["--batch", "0"], "--batch: must be >= 1"),
    ("benchmarks.env_throughput", ["--steps", "-3"], "--steps: must be >= 1"),
    ("benchmarks.search_throughput", ["--population", "2"], "--population: must be >= 4"),
    ("benchmarks.search_throughput", ["--generations", "1"], "--generations: must be >= 2"),
    ("benchmarks.search_throughput", ["--matmul", "bfloat16"], "apply to --controller plan"),
    ("benchmarks.agent_speed", ["--plan-calls", "0"], "--plan-calls: must be >= 1"),
    ("benchmarks.lyapunov_speed", ["--episodes", "0"], "--episodes: must be >= 1"),
    ("benchmarks.latency", ["--reps", "0"], "--reps: must be >= 1"),
    ("benchmarks.latency", ["--sparsities", "120"], "--sparsities in"),
    ("benchmarks.latency", ["--models", "MISSING"], "--models: no TD-MPC checkpoint"),
    ("benchmarks.latency", ["--round-groups", "nothing*"], "match none of the component groups"),
    ("experiments.export", ["--model", "MISSING"], "no TD-MPC checkpoint"),
    ("experiments.export", ["--steps", "0"], "--steps: must be >= 1"),
    ("experiments.export", ["--cross-compile", "rpi5", "--formats", "onnx"], "--cross-compile needs"),
    ("benchmarks.torch_reference", ["--plan-calls", "0"], "--plan-calls: must be >= 1"),
    ("benchmarks.plan_breakdown", ["--widths", "0"], "--widths must be >= 1"),
    ("benchmarks.plan_breakdown", ["--reps", "0"], "--reps: must be >= 1"),
    ("benchmarks.update_speed", ["--updates", "0"], "--updates: must be >= 1"),
    ("experiments.evaluate", ["--backend", "dm_control", "--gif"], "--gif is not supported"),
    ("benchmarks.compensation_speed", ["--finetune-steps", "1"], "--finetune-steps: must be >= 2"),
])
def test_bad_input(command, argv, message, tmp_path, capsys):
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "metadata.json").write_text(json.dumps({"format": "compact_jax.lyapunov", "version": 1}))
    shipped = str(default_checkpoint_path())
    argv = [{"CORRUPT": str(corrupt), "MISSING": str(tmp_path / "missing"), "SHIPPED": shipped}.get(a, a)
            for a in argv]
    out = tmp_path / "out"
    _refused(capsys, command, ["--out", str(out), *argv], message)
    assert not out.exists(), "nothing is written for bad input"


def test_train_lyapunov_refuses_a_busy_out_folder(tmp_path, capsys):
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("keep me")
    _refused(capsys, "experiments.train_lyapunov", ["--out", str(busy)], "not a Lyapunov checkpoint")
    assert [p.name for p in busy.iterdir()] == ["notes.txt"]


def test_a_real_process_prints_one_line_and_no_traceback(tmp_path):
    """The same from a shell: status 2, one ``error:`` line on stderr (mujoco's optional-backend notes aside)."""
    run = subprocess.run([sys.executable, "-m", "experiments.evaluate", "--controller", "policy", "--out",
                          str(tmp_path / "out"), "--checkpoint", str(tmp_path / "missing")],
                         capture_output=True, text=True, timeout=300)
    lines = [line for line in run.stderr.splitlines() if not line.startswith("Failed to import")]
    assert run.returncode == 2 and lines == [f"error: no TD-MPC checkpoint at {tmp_path / 'missing'}"], run.stderr
    assert "Traceback" not in run.stderr and not (tmp_path / "out").exists()



@pytest.mark.parametrize("command", COMMANDS)
def test_every_flag_says_what_it_does(command):
    parser = importlib.import_module(command).build_parser()
    assert parser.description, command
    for action in parser._actions:
        assert action.help, (command, action.option_strings)
