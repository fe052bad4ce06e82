"""Every command in experiments/ and benchmarks/ answers bad input the same way (experiments/cli.py): one line
``error: ...`` naming the problem, exit status 2, no traceback, nothing written — and before any expensive work,
which is why this whole matrix runs in seconds."""

import importlib
import json
import shutil
import re
import subprocess
import sys
from pathlib import Path

import pytest

from compact_jax.tdmpc.checkpoint import default_checkpoint_path

from cli_checks import refused as _refused

ROOT = Path(__file__).resolve().parents[1]


def _commands() -> list[str]:
    """Every command: the modules of experiments/ and benchmarks/ that define ``build_parser`` and ``main`` (not
    cli.py, not the private helpers, not report.py: it rebuilds the repository's own docs/results.md, has no --out, and
    has its own test), so a new command is in every test below without being listed."""
    found = []
    for package in ("experiments", "benchmarks"):
        for path in sorted((ROOT / package).glob("*.py")):
            text = path.read_text()
            if (not path.name.startswith("_") and path.stem not in ("cli", "report") and re.search(r"^def build_parser\b", text, re.M)
                    and re.search(r"^(def main\b|main = )", text, re.M)):
                found.append(f"{package}.{path.stem}")
    return found


COMMANDS = _commands()
WITH_CHECKPOINT = ["experiments.component_sensitivity", "experiments.evaluate", "experiments.lyapunov_report",
                   "experiments.pruning_groups", "experiments.sparsity_target", "experiments.stability_boundary",
                   "experiments.table3", "experiments.train_lyapunov", "benchmarks.latency",
                   "benchmarks.search_throughput", "benchmarks.compensation_speed", "benchmarks.plan_breakdown",
                   "benchmarks.gpu_profile"]
AGENT_ARGS = {"experiments.evaluate": ["--controller", "policy"]}  # the default controller needs no agent


@pytest.mark.parametrize("command", COMMANDS)
def test_out_is_required_and_checked_first(command, tmp_path, capsys):
    _refused(capsys, command, [], "required: --out")
    a_file = tmp_path / "a_file"
    a_file.write_text("keep")
    _refused(capsys, command, ["--out", str(a_file)], "exists and is not a directory")
    _refused(capsys, command, ["--out", str(a_file / "sub")], "cannot be created")
    # where nothing can be created, though os.access may say yes (as root under /proc): proven by trying
    _refused(capsys, command, ["--out", "/proc/compact_jax_out/results"], "--out '/proc/compact_jax_out/results' "
                                                                          "cannot be created")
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


def _agent_metadata(tmp_path: Path, shipped: Path, name: str, change=None) -> Path:
    """An agent folder holding only the shipped agent's metadata.json, ``change(metadata)`` applied (the config is
    read, and refused, before the params)."""
    meta = json.loads((shipped / "metadata.json").read_text())
    if change is not None:
        change(meta)
    (tmp_path / name).mkdir()
    (tmp_path / name / "metadata.json").write_text(json.dumps(meta))
    return tmp_path / name


def _set(section: str, field: str, value):
    return lambda meta: meta["config"][section].__setitem__(field, value)


def _infinite_criteria(tmp_path: Path, shipped: Path) -> Path:
    """The shipped V's metadata with its criteria's band and final infinite (read and refused before the arrays)."""
    meta = json.loads((shipped / "lyapunov" / "metadata.json").read_text())
    meta["criteria"] = {**meta["criteria"], "band": float("inf"), "final": float("inf")}
    (tmp_path / "infv").mkdir()
    (tmp_path / "infv" / "metadata.json").write_text(json.dumps(meta))  # JSON's Infinity
    return tmp_path / "infv"


def _evaluation(tmp_path: Path, name: str, **fields) -> Path:
    """A results.json of experiments.evaluate (3 episodes, seed 0) with ``fields`` replaced."""
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps({"seed": 0, "episodes": 3, "returns": [1.0, 2.0, 3.0], "integrator": "euler",
                                **fields}))
    return path


_BAD_RECORDS = {  # argv placeholder -> builder(tmp_path, shipped agent) of the bad record it stands for
    "BADMLP": lambda t, s: _agent_metadata(t, s, "badmlp", _set("model", "mlp_dim", "512")),
    "BADBOOL": lambda t, s: _agent_metadata(t, s, "badbool", _set("model", "num_channels", True)),
    "BADNAN": lambda t, s: _agent_metadata(t, s, "badnan", _set("train", "lr", float("nan"))),
    "NOPARAMS": lambda t, s: _agent_metadata(t, s, "noparams"),
    "INFV": _infinite_criteria,
    "BIGSEED": lambda t, s: _evaluation(t, "bigseed", seed=2**33),
    "HUGESEED": lambda t, s: _evaluation(t, "hugeseed", seed=2**70),
    "MANYEPISODES": lambda t, s: _evaluation(t, "manyepisodes", episodes=10**9),
}


@pytest.mark.parametrize("command, argv, message", [
    # an agent runs in the env it was trained on (the shipped one: Euler)
    ("experiments.evaluate", ["--controller", "policy", "--integrator", "rk4"], "trained with the euler"),
    ("experiments.lyapunov_report", ["--integrator", "rk4"], "trained with the euler"),
    ("experiments.stability_boundary", ["--integrator", "rk4"], "trained with the euler"),
    ("experiments.train_lyapunov", ["--integrator", "rk4"], "trained with the euler"),
    ("experiments.lyapunov_report", ["--lyapunov", "CORRUPT"], "corrupt"),
    ("experiments.stability_boundary", ["--lyapunov", "CORRUPT"], "corrupt"),
    ("experiments.stability_boundary", ["--resume"], "no search checkpoint"),  # before the 72 s sweep
    ("experiments.stability_boundary", ["--population", "2"], r"--population: must be in \[4, 65536\]"),
    ("experiments.stability_boundary", ["--sweep", "5,abc"], "comma-separated"),
    ("experiments.stability_boundary", ["--initial-coefficient", "2"], "--initial-coefficient"),
    ("experiments.stability_boundary", ["--round-kept", "8", "--round-groups", "nothing*"], "no group matches"),
    ("experiments.stability_boundary", ["--round-kept", "0"], r"--round-kept: must be in \[1, 1000000\]"),
    ("experiments.stability_boundary", ["--latency-budget-ms", "1"], "needs --latency-model"),
    ("experiments.stability_boundary", ["--latency-budget-ms", "-1", "--latency-model", "MISSING"], "must be > 0"),
    ("experiments.sparsity_target", ["--latency-budget-ms", "1", "--latency-model", "MISSING"], "no latency model"),
    ("experiments.sparsity_target", ["--latency-model", "MISSING"], "needs --latency-budget-ms"),
    ("experiments.stability_boundary", ["--importance", "magic"], "invalid choice: 'magic'"),
    ("experiments.stability_boundary", ["--compensation", "median"], "invalid choice: 'median'"),
    ("experiments.stability_boundary", ["--finetune-steps", "-1"], "--finetune-steps: must be >= 0"),
    ("experiments.stability_boundary", ["--rounds", "2"], "--rounds > 1 .* --finetune-steps"),
    ("experiments.stability_boundary", ["--ridge", "-1"], "--ridge: must be >= 0"),
    ("experiments.sparsity_target", ["--finetune-steps", "10", "--finetune-lr", "0"],
     r"--finetune-lr: must be in \(0, 1.0\]"),
    ("experiments.sparsity_target", ["--target", "0.95", "--tolerance", "0.1"], "band"),
    ("experiments.finetune", [], "--model is required"),
    ("experiments.finetune", ["--model", "MISSING"], "no pruned agent there"),
    ("experiments.finetune", ["--model", "SHIPPED"], "without a pruning plan"),
    ("experiments.finetune", ["--model", "MISSING", "--steps", "0"], "--steps: must be >= 1"),
    ("experiments.component_sensitivity", ["--coefficients", "0.5,1.5"], "--coefficients"),
    ("experiments.component_sensitivity", ["--compensations", "none,median"], "--compensations"),
    ("experiments.component_sensitivity", ["--importance", "magic"], "invalid choice: 'magic'"),
    ("experiments.stability_boundary", ["--time-budget", "0"], "--time-budget: must be > 0"),
    ("experiments.sparsity_target", ["--preset", "tiny", "--blocks", "8"], "--blocks 8 exceeds the population 4"),
    ("experiments.table3", ["--controller", "policy", "--groups", "nothing*"], "match none of the searched groups"),
    ("experiments.table3", ["--sparsities", "150"], r"--sparsities percentages must be in \[0, 100\)"),
    ("experiments.table3", ["--controller", "policy", "--sparsities", "40"], "above --max-coefficient|can remove|out of reach"),
    ("experiments.table3", ["--controller", "policy", "--sparsities", "10", "--searched", "MISSING"],
     "--searched: no results file"),
    ("experiments.table3", ["--sparsities", "0"], "at least one level above 0"),
    ("experiments.stability_boundary", ["--planner", "light"], "need --controller plan"),
    ("experiments.sparsity_target", ["--target", "0.9", "--preset", "tiny", "--risk", "0.9"],
     "out of reach|above --max-coefficient"),
    ("experiments.evaluate", ["--episodes", "0"], "--episodes: must be >= 1"),
    ("experiments.evaluate", ["--controller", "mpc"], "invalid choice"),
    ("experiments.train_tdmpc", ["--steps", "-3"], "steps must be >= 1"),
    ("experiments.train_tdmpc", ["--resume"], "no training checkpoint"),
    ("experiments.train_lyapunov", ["--episodes", "1"], "--episodes: must be >= 2"),
    ("experiments.return_bound", ["--samples", "10"], "--samples: must be >= 100"),
    ("experiments.return_bound", ["--compare", "MISSING"], "no such file"),
    ("experiments.return_bound", ["--compare", "BADTYPES"], r"\['seed', 'returns', 'integrator'\] have the wrong type"),
    ("experiments.export", ["--controller", "policy", "--planner", "light"], "--planner needs --controller plan"),
    ("experiments.export", ["--rounding-control"], "--rounding-control needs --closed-loop-episodes"),
    ("experiments.export", ["--verdict-draws", "3", "--closed-loop-episodes", "2"], "--verdict-draws 3 can never show"),
    ("experiments.export", ["--verdict-draws", "5"], "--verdict-draws needs --closed-loop-episodes"),
    ("experiments.export", ["--verdict-draws", "0"], "--verdict-draws: must be >= 1"),
    ("experiments.export", ["--draw-steps", "4"], "--draw-steps needs --closed-loop-episodes"),
    ("experiments.export", ["--draw-steps", "0"], "--draw-steps: must be >= 1"),
    ("experiments.evaluate", ["--controller", "policy", "--checkpoint", "BADENV"], "its env block must be a dict"),
    ("benchmarks.env_throughput", ["--batch", "0"], "--batch: must be >= 1"),
    ("benchmarks.env_throughput", ["--steps", "-3"], "--steps: must be >= 1"),
    ("benchmarks.search_throughput", ["--population", "2"], r"--population: must be in \[4, 65536\]"),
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
    ("benchmarks.hidden_layer", ["--rows", "0"], "--rows: must be >= 1"),
    ("benchmarks.hidden_layer", ["--matmul", "float32"], "--matmul: invalid choice"),
    ("benchmarks.hidden_layer", ["--rows", "100"], "fill none of the kernel's tiles"),
    ("benchmarks.gpu_profile", ["--controller", "policy", "--matmul", "bfloat16"], "--matmul applies to --controller plan"),
    ("benchmarks.plan_breakdown", ["--reps", "0"], "--reps: must be >= 1"),
    ("benchmarks.update_speed", ["--updates", "0"], "--updates: must be >= 1"),
    ("experiments.evaluate", ["--backend", "dm_control", "--gif"], "--gif is not supported"),
    ("benchmarks.compensation_speed", ["--finetune-steps", "1"], "--finetune-steps: must be >= 2"),
    # agent and V metadata checked field by field on load (TDMPCConfig.from_dict, lyapunov.io): no TypeError later
    ("experiments.evaluate", ["--controller", "policy", "--checkpoint", "BADMLP"],
     r"bad config in metadata.json \(model.mlp_dim must be an integer, got '512'\)"),
    ("experiments.stability_boundary", ["--checkpoint", "BADMLP"], r"model.mlp_dim must be an integer, got '512'"),
    ("experiments.lyapunov_report", ["--checkpoint", "BADBOOL"], "model.num_channels must be an integer, got True"),
    ("experiments.train_lyapunov", ["--checkpoint", "BADNAN"], "train.lr must be a finite number, got nan"),
    ("experiments.evaluate", ["--controller", "policy", "--checkpoint", "NOPARAMS"], r"params/ is missing \(no such"),
    ("experiments.lyapunov_report", ["--lyapunov", "INFV"],
     r"bad criteria in metadata.json \(band must be a finite number, got inf\)"),
    ("experiments.stability_boundary", ["--lyapunov", "INFV"], "band must be a finite number, got inf"),
    # impossible values: the documented bounds (experiments/cli.py *_MAX, lyapunov_validate.RANGES)
    ("experiments.stability_boundary", ["--population", "1000000000"], r"--population: must be in \[4, 65536\]"),
    ("experiments.stability_boundary", ["--round-kept", str(10**12)], r"--round-kept: must be in \[1, 1000000\]"),
    ("experiments.stability_boundary", ["--round-kept", "100000"], "exceeds the units of every prunable group"),
    ("experiments.stability_boundary", ["--std-init", "1e12"], r"--std-init: must be in \(0, 10.0\]"),
    ("experiments.stability_boundary", ["--initial-coefficient", "0"],
     r"--initial-coefficient: must be in \(0, 1\]"),
    ("experiments.sparsity_target", ["--max-verify-episodes", str(10**12)],
     r"--max-verify-episodes: must be in \[1, 100000\]"),
    ("experiments.finetune", ["--max-verify-episodes", str(10**12)],
     r"--max-verify-episodes: must be in \[1, 100000\]"),
    ("experiments.finetune", ["--finetune-lr", "1e12"], r"--finetune-lr: must be in \(0, 1.0\]"),
    ("experiments.stability_boundary", ["--finetune-batch-size", "-1"],
     r"--finetune-batch-size: must be in \[1, 65536\]"),
    ("experiments.stability_boundary", ["--finetune-batch-size", "64"], "only act with --finetune-steps > 0"),
    ("experiments.sparsity_target", ["--finetune-lr", "0.01", "--finetune-collect-every", "5"],
     "--finetune-lr, --finetune-collect-every only act with --finetune-steps > 0"),
    ("experiments.train_tdmpc", ["--lr", "1e12"], r"--lr: must be in \(0, 1.0\]"),
    ("experiments.train_tdmpc", ["--lr-decay-steps", "0"], "--lr-decay-steps: must be >= 1"),
    ("experiments.train_tdmpc", ["--lr-decay-start", "-1"], "--lr-decay-start: must be >= 0"),
    ("experiments.train_tdmpc", ["--lr-final", "1e-5"], "only act with a learning-rate decay: give --lr-decay-start"),
    ("experiments.lyapunov_validate", ["--controller", "policy", "drop:5000"],
     r"drop:5000: drop takes an agent step below the \d+ steps a verdict episode runs"),
    ("experiments.lyapunov_validate", ["--controller", "late:90000", "--verdict", "tiny"],
     r"late takes an agent step below the \d+ steps .* with --verdict tiny"),
    ("experiments.return_bound", ["--compare", "BIGSEED"], r"seed 8589934592 is outside \[0, 4294967295\]"),
    ("experiments.return_bound", ["--compare", "HUGESEED"], f"seed {2**70} is outside"),
    ("experiments.return_bound", ["--compare", "MANYEPISODES"], r"episodes 1000000000 is outside \[1, 100000\]"),
    ("experiments.return_bound", ["--episodes", "1000000000"], r"--episodes: must be in \[1, 100000\]"),
    ("benchmarks.compensation_speed", ["--population", "1000000"], r"--population: must be in \[1, 65536\]"),
    ("benchmarks.compensation_speed", ["--batch-size", "128", "1000000"], r"--batch-size: must be in \[1, 65536\]"),
    # nan and inf are refused by every float flag (cli.number and its named types), not run with
    ("experiments.sparsity_target", ["--target", "nan"], "--target: must be a finite number, got nan"),
    ("experiments.sparsity_target", ["--target", "1.5"], r"--target: must be in \[0, 1\]"),
    ("experiments.sparsity_target", ["--tolerance", "inf"], "--tolerance: must be a finite number"),
    ("experiments.sparsity_target", ["--finetune-lr", "nan"], "--finetune-lr: must be a finite number"),
    ("experiments.export", ["--tolerance", "nan"], "--tolerance: must be a finite number"),
    ("experiments.export", ["--tolerance", "-1"], "--tolerance: must be >= 0"),
    ("experiments.finetune", ["--finetune-lr", "inf"], "--finetune-lr: must be a finite number"),
    ("experiments.train_tdmpc", ["--lr", "nan"], "--lr: must be a finite number"),
    ("experiments.train_tdmpc", ["--lr", "0"], r"--lr: must be in \(0, 1.0\]"),
    ("experiments.train_tdmpc", ["--lr-final", "nan"], "--lr-final: must be a finite number"),
    ("experiments.train_tdmpc", ["--updates-per-step", "inf"], "--updates-per-step: must be a finite number"),
    ("experiments.train_tdmpc", ["--time-budget", "nan"], "--time-budget: must be a finite number"),
    ("experiments.stability_boundary", ["--ridge", "nan"], "--ridge: must be a finite number"),
    ("experiments.component_sensitivity", ["--ridge", "inf"], "--ridge: must be a finite number"),
    ("experiments.table3", ["--ridge", "nan"], "--ridge: must be a finite number"),
    ("experiments.stability_boundary", ["--latency-budget-ms", "inf", "--latency-model", "MISSING"],
     "--latency-budget-ms: must be a finite number"),
    ("experiments.stability_boundary", ["--std-init", "0"], r"--std-init: must be in \(0, 10.0\]"),
    ("experiments.stability_boundary", ["--initial-coefficient", "nan"], "--initial-coefficient: must be a finite"),
    ("experiments.stability_boundary", ["--max-coefficient", "0"], r"--max-coefficient: must be in \(0, 1\]"),
    ("experiments.table3", ["--max-coefficient", "inf"], "--max-coefficient: must be a finite number"),
    ("experiments.train_lyapunov", ["--boost", "nan"], "--boost: must be a finite number"),
    ("experiments.train_lyapunov", ["--max-velocity", "inf"], "--max-velocity: must be a finite number"),
    ("experiments.return_bound", ["--target", "nan"], "--target: must be a finite number"),
    ("benchmarks.latency", ["--sparsities", "20", "inf"], "--sparsities: must be a finite number"),
    # flags that only mean something with another one
    ("benchmarks.search_throughput", ["--planner", "light"], "--planner.* apply to --controller plan"),
    ("benchmarks.search_throughput", ["--blocks", "8", "--population", "4"], "--blocks 8 exceeds the population 4"),
    ("benchmarks.search_throughput", ["--blocks", "1", "8", "--population", "8", "4"],
     "--blocks 8 exceeds the population 4"),
    ("experiments.table3", ["--controller", "policy", "--planner", "light"], "need --controller plan"),
    ("experiments.table3", ["--controller", "policy", "--matmul", "bfloat16"], "need --controller plan"),
])
def test_bad_input(command, argv, message, tmp_path, capsys):
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "metadata.json").write_text(json.dumps({"format": "compact_jax.lyapunov", "version": 1}))
    shipped = str(default_checkpoint_path())
    badtypes = tmp_path / "badtypes.json"  # an evaluate results.json whose fields have the wrong types
    badtypes.write_text(json.dumps({"returns": 5, "seed": "x", "integrator": ["euler"], "episodes": 3}))
    if "BADENV" in argv:  # the shipped agent whose metadata's env block is not a dict
        shutil.copytree(shipped, tmp_path / "badenv", ignore=shutil.ignore_patterns("lyapunov"))
        meta = json.loads((tmp_path / "badenv" / "metadata.json").read_text())
        (tmp_path / "badenv" / "metadata.json").write_text(json.dumps({**meta, "env": 5}))
    made = {name: str(build(tmp_path, Path(shipped))) for name, build in _BAD_RECORDS.items() if name in argv}
    argv = [{"CORRUPT": str(corrupt), "MISSING": str(tmp_path / "missing"), "SHIPPED": shipped,
             "BADTYPES": str(badtypes), "BADENV": str(tmp_path / "badenv"), **made}.get(a, a) for a in argv]
    out = tmp_path / "out"
    _refused(capsys, command, ["--out", str(out), *argv], message)
    assert not out.exists(), "nothing is written for bad input"


def test_commands_are_found():
    """The glob behind COMMANDS finds the commands (a broken one would make the tests above vacuous)."""
    assert len(COMMANDS) >= 20 and {"experiments.evaluate", "experiments.train_tdmpc", "benchmarks.latency",
                                    "benchmarks.search_throughput"} <= set(COMMANDS), COMMANDS
    assert not any(c.endswith((".cli", ".coefficient_search", ".plots", ".timing")) for c in COMMANDS), COMMANDS


def test_seeds_outside_what_a_prng_key_takes_are_refused(tmp_path, capsys):
    """--seed (cli.add_seed) is in [0, 2**32 - 1]: jax.random.PRNGKey keeps 32 bits (2**32 gives seed 0's key)
    and raises OverflowError from 2**63."""
    out = tmp_path / "out"
    seeded = [c for c in COMMANDS if "--seed" in importlib.import_module(c).build_parser()._option_string_actions]
    assert len(seeded) >= 15, seeded
    for command in seeded:
        for seed in (2**70, 2**32, -1):
            _refused(capsys, command, ["--out", str(out), "--seed", str(seed)], r"--seed: must be in \[0, 4294967295\]")
        _refused(capsys, command, ["--out", str(out), "--seed", "1.5"], "--seed: takes an integer")
        parser = importlib.import_module(command).build_parser()
        assert parser.parse_args(["--out", str(out), "--seed", str(2**32 - 1)]).seed == 2**32 - 1, command
    assert not out.exists()


_HELP_AND_UNKNOWN_FLAG = """
import contextlib, importlib, io, json, sys, traceback
out, commands, report = sys.argv[1], sys.argv[2:], {}
modules = {c: importlib.import_module(c) for c in commands}  # imports (and their notes on stderr) first
for command, module in modules.items():
    for case, argv in (("help", ["--help"]), ("unknown", ["--out", out, "--no-such-flag"])):
        stdout, stderr, code = io.StringIO(), io.StringIO(), None
        try:
            with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
                module.main(argv)
        except SystemExit as e:
            code = e.code
        except BaseException:
            stderr.write(traceback.format_exc())
            code = "raised"
        report[f"{command} {case}"] = {"code": code, "stdout": stdout.getvalue(), "stderr": stderr.getvalue()}
print(json.dumps(report))
"""


def test_every_command_answers_help_and_refuses_an_unknown_flag(tmp_path):
    """``--help``: usage on stdout, exit 0; a flag that does not exist: one ``error:`` line, exit 2, nothing
    written. One process for all the commands (each import of jax costs seconds)."""
    out = tmp_path / "out"
    run = subprocess.run([sys.executable, "-c", _HELP_AND_UNKNOWN_FLAG, str(out), *COMMANDS], capture_output=True,
                         text=True, timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-3000:]
    report = json.loads(run.stdout.splitlines()[-1])
    for command in COMMANDS:
        help_, unknown = report[f"{command} help"], report[f"{command} unknown"]
        assert help_["code"] == 0 and help_["stdout"].startswith("usage: ") and "--out" in help_["stdout"], (
            command, help_)
        assert "Traceback" not in help_["stderr"] and "Traceback" not in unknown["stderr"], (command, report)
        assert unknown["code"] == 2 and unknown["stderr"].splitlines() == [
            "error: unrecognized arguments: --no-such-flag"], (command, unknown)
    assert not out.exists()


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


def test_a_command_stopped_at_its_time_budget_prints_why_and_returns_its_state(tmp_path, capsys):
    """``Unfinished`` (a search stopped between generations by --time-budget, checkpointed): the message on stdout,
    the partial result returned, status 0, and nothing else written."""
    from experiments import cli

    def run(args):
        (Path(args.out) / "search").mkdir(parents=True, exist_ok=True)  # what the stopped search leaves: its checkpoint only
        raise cli.Unfinished("stopped at the time budget after 1 of 2 generations; continue with --resume",
                             {"complete": False, "generations_done": 1, "generations": 2})

    p = cli.parser("x", None)
    cli.add_out(p, "the run")
    out = tmp_path / "o"
    result = cli.main(run, p, ["--out", str(out)])
    assert result == {"complete": False, "generations_done": 1, "generations": 2}
    assert "continue with --resume" in capsys.readouterr().out
    assert sorted(q.name for q in out.iterdir()) == ["search"]


def test_the_searches_round_the_layers_their_controller_spends_its_time_in():
    """``--round-groups``' default: the encoder convs for the policy; under the planner also every rolled-out MLP
    (on TOLD's group names; the latent coupling group "encoder" stays whole); an explicit flag wins."""
    import fnmatch

    from experiments.coefficient_search import round_groups
    from experiments.stability_boundary import build_parser

    def parsed(*argv):
        return round_groups(build_parser().parse_args(["--out", "x", *argv]))

    assert parsed() == ("encoder/Conv_*",)
    plan = parsed("--controller", "plan")
    names = ["encoder/Conv_0", "encoder/Conv_3", "dynamics/Dense_0", "reward/Dense_1", "pi/Dense_0", "q1/Dense_1",
             "q2/Dense_0", "encoder"]  # "encoder": the latent coupling group, never rounded
    assert [n for n in names if any(fnmatch.fnmatchcase(n, p) for p in plan)] == names[:-1]
    assert parsed("--controller", "plan", "--round-groups", "q1/*") == ("q1/*",)
