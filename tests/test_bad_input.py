"""Bad input refused before any work, with one ``error:`` line, exit status 2 and nothing written (issue 40): an
``--out`` that cannot be created (proven by creating it), agent metadata of the wrong types, a damaged agent
folder (no Orbax log lines before the error), and ``--resume`` of a search whose checkpoint, history or verdict
batches are corrupt (refused before the calibration). The flag-level cases are in test_cli.py's matrix."""

import dataclasses
import json
import os
import random
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from compact_jax import checkpoint
from compact_jax.io import atomic_savez
from compact_jax.lyapunov.closed_loop import TRACE_FIELDS
from compact_jax.search.experiment import VERDICT_CACHE, check_verdict_cache, trace_problem
from compact_jax.search.state import CHECKPOINT_DIR, HISTORY_FILE, SearchState, check_resumable, save_search
from compact_jax.tdmpc.checkpoint import default_checkpoint_path
from compact_jax.tdmpc.config import TDMPCConfig
from experiments import cli, stability_boundary

from cli_checks import refused as _refused

ROOT = Path(__file__).resolve().parents[1]


# -- --out: created (and removed again) before any work -----------------------------------------------------------
def _command(run):
    p = cli.parser("x", None)
    cli.add_out(p, "the run")
    return lambda argv: cli.main(run, p, argv)


def test_out_is_proven_by_creating_it_and_nothing_is_left(tmp_path, capsys, monkeypatch):
    calls = []

    def refuses_later(args):  # bad input found after the --out check: the probe must have left nothing
        calls.append(sorted(p.name for p in tmp_path.iterdir()))
        raise ValueError("bad input found later")

    deep = tmp_path / "new" / "deeper" / "out"
    with pytest.raises(SystemExit) as exit_info:
        _command(refuses_later)(["--out", str(deep)])
    assert exit_info.value.code == 2 and capsys.readouterr().err == "error: bad input found later\n"
    assert calls == [[]] and sorted(p.name for p in tmp_path.iterdir()) == []  # made, proven, removed again
    existing = tmp_path / "existing"
    existing.mkdir()
    (existing / "keep.txt").write_text("keep")
    assert cli.check_out(existing) == existing and [p.name for p in existing.iterdir()] == ["keep.txt"]
    # never os.access: it says yes as root where nothing can be created, and no would not stop a real write
    monkeypatch.setattr(os, "access", lambda *a, **k: True)
    with pytest.raises(SystemExit) as exit_info:
        _command(lambda args: calls.append("ran"))(["--out", "/proc/compact_jax_out/run"])
    assert exit_info.value.code == 2 and calls == [[]]  # refused before run
    assert capsys.readouterr().err == ("error: --out '/proc/compact_jax_out/run' cannot be created (No such file or "
                                       "directory)\n")
    monkeypatch.setattr(os, "access", lambda *a, **k: False)
    assert cli.check_out(tmp_path / "fine") == tmp_path / "fine" and not (tmp_path / "fine").exists()
    out = _command(lambda args: cli.out_dir(args))(["--out", str(deep)])  # a run that gets there creates it
    assert out == deep and deep.is_dir() and not list(deep.iterdir())


# -- agent records ------------------------------------------------------------------------------------------------
def test_agent_config_fields_are_checked_by_type_and_named():
    good = TDMPCConfig.default().to_dict()
    assert TDMPCConfig.from_dict(json.loads(json.dumps(good))) == TDMPCConfig.default()
    for section, field, value, message in (
            ("model", "mlp_dim", "512", "model.mlp_dim must be an integer, got '512'"),
            ("model", "latent_dim", 50.0, "model.latent_dim must be an integer, got 50.0"),
            ("model", "num_channels", True, "model.num_channels must be an integer, got True"),
            ("model", "strides", [2, 0, 1, 1], "model: kernel_sizes and strides must be >= 1"),
            ("model", "obs_shape", [28, 28], "model.obs_shape must be a list of 3"),
            ("model", "widths", [["pi/Dense_0", "x"]], "model.widths must be a list"),
            ("planner", "temperature", float("nan"), "planner.temperature must be a finite number, got nan"),
            ("planner", "matmul", 16, "planner.matmul must be a string, got 16"),
            ("train", "lr", float("inf"), "train.lr must be a finite number, got inf"),
            ("train", "lr_decay_start", "10", "train.lr_decay_start must be an integer or null, got '10'"),
            ("train", "std_schedule", [0.5, 0.05, 10], "train.std_schedule must be a dict, got list"),
            ("train", "collect_planner", 3, "train.collect_planner must be a dict, got int")):
        bad = json.loads(json.dumps(good))
        bad[section][field] = value
        with pytest.raises(ValueError) as info:
            TDMPCConfig.from_dict(bad)
        assert message in str(info.value), (field, str(info.value))
    with pytest.raises(ValueError, match="no \\['planner'\\] section"):
        TDMPCConfig.from_dict({"model": good["model"], "train": good["train"]})
    with pytest.raises(ValueError, match="not a TDMPCConfig dict: got list"):
        TDMPCConfig.from_dict([good])


_EVALUATE_EACH = """
import sys
from experiments import evaluate
out, checkpoints = sys.argv[1], sys.argv[2:]
for path in checkpoints:
    try:
        evaluate.main(["--controller", "policy", "--episodes", "1", "--checkpoint", path, "--out", out])
    except SystemExit as e:
        print(f"=== exit {e.code}", file=sys.stderr, flush=True)
"""


def test_a_damaged_agent_folder_is_one_error_line_without_orbax_logs(tmp_path):
    """A real process (Orbax logs through absl onto stderr): a missing params/ folder and params/ overwritten with
    random bytes each give exactly one ``error:`` line (mujoco's optional-backend notes aside), exit status 2."""
    shipped = default_checkpoint_path()
    missing = tmp_path / "missing_params"
    missing.mkdir()
    shutil.copy(shipped / "metadata.json", missing / "metadata.json")
    scrambled = tmp_path / "scrambled"
    scrambled.mkdir()
    shutil.copy(shipped / "metadata.json", scrambled / "metadata.json")
    shutil.copytree(shipped / "params", scrambled / "params")
    rng = random.Random(0)
    for f in sorted(p for p in (scrambled / "params").rglob("*") if p.is_file()):
        f.write_bytes(rng.randbytes(f.stat().st_size))
    run = subprocess.run([sys.executable, "-c", _EVALUATE_EACH, str(tmp_path / "out"), str(missing), str(scrambled)],
                         capture_output=True, text=True, timeout=300, cwd=ROOT)
    lines = [line for line in run.stderr.splitlines() if not line.startswith("Failed to import")]
    assert lines == [f"error: checkpoint {missing} is corrupt: params/ is missing (no such folder)", "=== exit 2",
                     f"error: checkpoint {scrambled} is corrupt: params/ holds no Orbax PyTree", "=== exit 2"], (
        run.stderr)
    assert not (tmp_path / "out").exists()


# -- --resume of a corrupt search -------------------------------------------------------------------------------
ARGV = ["--preset", "tiny", "--verdict", "tiny", "--max-verify-episodes", "4", "--risk", "0.9", "--no-progress"]
DIM = 3  # searched groups of the fabricated CMA-ES state (the checks need no problem: they run before it loads)


def _traces(p: int = 2, k: int = 2, trunk: int = 9, branches: int = 3, branch: int = 5) -> dict[str, np.ndarray]:
    """Arrays shaped as one stored verdict batch (``select.verdict_batch``)."""
    out = {}
    for name in TRACE_FIELDS:
        steps = branch if name.startswith("branch_") else trunk
        steps += 0 if name.endswith(("reward", "invalid")) else 1
        shape = (p, k, branches, steps) if name.startswith("branch_") else (p, k, steps)
        out[name] = np.zeros(shape, bool) if name.endswith("invalid") else np.zeros(shape, np.float32)
    return out


@pytest.fixture(scope="module")
def resumable(tmp_path_factory):
    """An OUT folder a ``stability_boundary --resume`` with ``ARGV`` accepts (settings as the flags give them, a
    CMA-ES state before its first generation, one verdict batch), and those settings."""
    from evosax.algorithms import CMA_ES

    from experiments.coefficient_search import search_config, settings, verdict_config

    out = tmp_path_factory.mktemp("resume") / "out"
    args = stability_boundary.build_parser().parse_args(["--out", str(out), *ARGV])
    config = search_config(args)
    expected = {"seed": args.seed, "search": dataclasses.asdict(config), "pruning": settings(args).pruning(0),
                "verdict": verdict_config(args).to_dict()}
    es = CMA_ES(population_size=config.population, solution=jnp.zeros(DIM))
    save_search(out / "search", SearchState(settings=expected, cma=es.init(jax.random.key(0), jnp.zeros(DIM),
                                                                          es.default_params)))
    atomic_savez(out / "search" / VERDICT_CACHE / f"{'0' * 64}.npz", **_traces())
    check_resumable(out / "search", expected)  # the intact folder passes every check
    check_verdict_cache(out, resume=True)
    return out


def _state(search: Path) -> tuple[dict, dict]:
    path = search / CHECKPOINT_DIR
    metadata = json.loads((path / checkpoint.METADATA).read_text())
    return metadata, checkpoint.restore(path, "state", metadata["arrays"], check_finite=False)


def _save_state(search: Path, metadata: dict, state: dict) -> None:
    checkpoint.save(search / CHECKPOINT_DIR, {**metadata, "arrays": checkpoint.tree_shapes(state)}, {"state": state})


def _no_state(search):
    shutil.rmtree(search / CHECKPOINT_DIR / "state")


def _scrambled_state(search):
    rng = random.Random(1)
    for f in sorted(p for p in (search / CHECKPOINT_DIR / "state").rglob("*") if p.is_file()):
        f.write_bytes(rng.randbytes(max(f.stat().st_size, 8)))


def _misshaped_state(search):
    metadata, state = _state(search)
    _save_state(search, metadata, {**state, "C": np.zeros(DIM, np.float32)})


def _nan_state(search):
    metadata, state = _state(search)
    _save_state(search, metadata, {**state, "mean": np.full(DIM, np.nan, np.float32)})


def _later_state(search):
    metadata, state = _state(search)
    _save_state(search, metadata, {**state, "generation_counter": np.asarray(2, np.int32)})


def _bad_rows(search):
    path = search / CHECKPOINT_DIR / checkpoint.METADATA
    metadata = json.loads(path.read_text())
    metadata["history"]["rows"] = "garbage"
    path.write_text(json.dumps(metadata))


def _verdicts(search: Path) -> Path:
    return search / VERDICT_CACHE


def _verdicts_a_file(search):
    shutil.rmtree(_verdicts(search))
    _verdicts(search).write_text("not a folder")


def _other_arrays(search):
    np.savez(_verdicts(search) / f"{'1' * 64}.npz", a=np.zeros(3), b=np.ones(2))


def _misshaped_batch(search):
    np.savez(_verdicts(search) / f"{'2' * 64}.npz", **{**_traces(), "reward": np.zeros((2, 2, 10), np.float32)})


def _unreadable_batch(search):
    (_verdicts(search) / f"{'3' * 64}.npz").write_bytes(b"PK\x03\x04 not a zip")


@pytest.mark.parametrize("corrupt, message", [
    (_no_state, r"state/ is missing \(no such folder\)"),
    (_scrambled_state, "is corrupt: (params|state)/ holds no Orbax PyTree|is corrupt: cannot (read|restore) state/"),
    (_misshaped_state, r"state/ arrays \['C'\] are not shaped as a CMA-ES state"),
    (_nan_state, r"holds a non-finite CMA-ES state \(\['mean'\]\)"),
    (_later_state, "is inconsistent: its history has 0 generations, its CMA-ES state 2"),
    (_bad_rows, "is corrupt: malformed search history"),
    (lambda s: (s / HISTORY_FILE).write_text("{garbage"), "history.json' is corrupt: unreadable"),
    (lambda s: (s / HISTORY_FILE).write_text("[1, 2]"), "history.json' is corrupt: not a search history"),
    (_verdicts_a_file, "the verdict cache .* is not a folder"),
    (_other_arrays, r"the verdict batch .*1111\.npz' is corrupt: it lacks \['v', 'angle'"),
    (_misshaped_batch, r"2222\.npz' is corrupt: mis-shaped reward \[2, 2, 10\] \(not \[2, 2, 9\]\)"),
    (_unreadable_batch, r"3333\.npz' is corrupt: unreadable"),
])
def test_resume_refuses_a_corrupt_search_before_the_calibration(resumable, corrupt, message, tmp_path, capsys):
    out = tmp_path / "out"
    shutil.copytree(resumable, out)
    corrupt(out / "search")
    before = sorted(str(p.relative_to(out)) for p in out.rglob("*"))
    _refused(capsys, "experiments.stability_boundary", ["--out", str(out), "--resume", *ARGV], message)
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*")) == before, "nothing is written"


def test_sparsity_target_resume_and_a_fresh_run_check_the_verdict_batches(resumable, tmp_path, capsys):
    out = tmp_path / "out"
    shutil.copytree(resumable, out)
    _other_arrays(out / "search")
    argv = ["--out", str(out), "--resume", "--target", "0.05", "--tolerance", "0.01", *ARGV]
    _refused(capsys, "experiments.sparsity_target", argv, "1111.npz' is corrupt: it lacks")
    _verdicts_a_file(out / "search")  # a fresh run clears the batches, but cannot write into a file
    _refused(capsys, "experiments.stability_boundary", ["--out", str(out), *ARGV], "verdict cache .* is not a folder")
    assert (out / "search" / VERDICT_CACHE).read_text() == "not a folder"


def test_trace_problem_reads_the_shapes_of_verdict_batches():
    assert trace_problem(_traces()) is None and trace_problem(_traces(p=1, k=5, branches=18)) is None
    assert "branch_v" in trace_problem({**_traces(), "branch_v": np.zeros((2, 2, 6), np.float32)})
    assert "wrong dtype" in trace_problem({**_traces(), "invalid": np.zeros((2, 2, 9), np.float32)})
    assert "mis-shaped branch_reward" in trace_problem({**_traces(), "branch_reward": np.zeros((2, 2, 3, 6))})
