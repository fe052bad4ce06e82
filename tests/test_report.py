"""experiments.report: the committed results tables are what the committed results files generate, and records of any
schema render (a missing field is "—"). Pure file work: no JAX program runs."""

import argparse
import json

import pytest

from experiments import report


def test_committed_tables_equal_a_fresh_generation():
    stale = report.stale()
    assert not stale, (f"{', '.join(p.as_posix() for p in stale)} differ from what the committed results files "
                       f"generate: run `{report.COMMAND}` and commit the result")


def test_generation_is_deterministic():
    assert report.generate() == report.generate()


NEW_SEARCH = {  # the keys experiment_result writes, with a passing confirmation
    "experiment": "stability_boundary", "seed": 3, "controller": "policy", "criterion": "both", "risk": 0.05,
    "stable": True, "stated_confidence": 0.975, "max_stable_sparsity": 0.2345, "sparsity": 0.2345,
    "boundary": {"gate": 0.2345, "physical": 0.3, "lyapunov": 0.2345, "gate_verified": 0.2345},
    "verification": {"gate": {"k": 141, "n": 141, "rate": 1.0, "interval": [0.97, 1.0], "lower_bound": 0.979},
                     "physical": {"k": 141, "n": 141}, "lyapunov": {"k": 141, "n": 141}, "return_mean": 830.0,
                     "dense_return_mean": 840.0},
    "confirmation": {"gate": {"k": 141, "n": 141, "rate": 1.0, "interval": [0.97, 1.0], "lower_bound": 0.979}},
    "margin": {"dense": {"kick": 0.4}, "pruned": {"kick": 0.3}, "tolerance": 0.1, "kept": True},
    "tests_made": {"tests": 1, "confirmations": 1, "curve_points": 4}, "backed_off": False,
    "boundary_curve": [{"alpha": 0.25, "sparsity": 0.05, "episodes": 20, "gate": {"k": 20, "n": 20, "rate": 1.0}}],
    "return_mean": 830.0, "dense_return_mean": 840.0,
    "machine": {"cpu": "Some CPU", "isa": "avx2", "cores": 2},
}


def _repo(tmp_path, records: dict[str, object]):
    for rel, data in records.items():
        path = tmp_path / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(data if isinstance(data, str) else json.dumps(data))
    (tmp_path / "README.md").write_text(f"# x\n\n{report.BEGIN}\nold table\n{report.END}\n\nafter\n")
    return tmp_path


def _row(text: str, name: str) -> str:
    return next(line for line in text.splitlines() if line.startswith(f"| `{name}` |"))


def test_records_missing_fields_still_render(tmp_path):
    root = _repo(tmp_path, {
        "experiments/results/new/results.json": NEW_SEARCH,
        "experiments/results/bare/results.json": {"experiment": "sparsity_target"},  # a search with nothing else
        "experiments/results/odd/results.json": {"something": [1, 2]},  # no kind at all
        "experiments/results/validate/results.json": {"accepting_set": {}, "controllers": [{"name": "policy"}],
                                                      "must_fail_certified": {"physical": 0, "certified": 0}},
        "experiments/results/eval/results.json": {"controller": "plan", "mean_reward": 800.0},  # old names only
        "experiments/results/export/results.json": {"formats": {"onnx": {}},
                                                    "closed_loop": {"formats": {"onnx": {}}}},
        "experiments/results/list/results.json": [1, 2, 3],  # not an object: skipped
        "benchmarks/results/latency_x/results.json": {"benchmark": "latency"},
        "benchmarks/results/unknown_cpu.json": {"benchmark": "nobody_knows", "device": "NVIDIA X"},
        "benchmarks/results/nothing.json": {},
    })
    got = report.generate(root)
    md, readme = got[report.RESULTS_MD], got[report.README]
    assert "| `bare` | sparsity_target | — | — | — | — | — | — | — | — | — |" in md
    new = _row(md, "new")
    for value in ("23.45 %", "yes", "141/141", "97.9 %", "97.5 %", "830.0 / 840.0", "Some CPU, AVX2, 2 cores"):
        assert value in new
    assert "30.00 %" in md and "0.30 / 0.40" in md  # the physical boundary, the margins
    assert "`odd`" in md and "`list`" not in md
    assert "certified 0, physical 0" in md  # must_fail_certified per part
    assert "800.0 ± —" in _row(md, "eval")
    assert "| `unknown_cpu.json` | nobody_knows | NVIDIA X | — |" in md
    assert "| `nothing.json` | — | — | — |" in md
    # the README: the summary table between the markers, the rest untouched
    assert readme.startswith("# x\n\n" + report.BEGIN + "\n| record |") and readme.endswith(report.END + "\n\nafter\n")
    assert "old table" not in readme and "`new`" in readme and "`validate`" not in readme


def test_check_fails_until_regenerated(tmp_path, capsys):
    root = _repo(tmp_path, {"experiments/results/new/results.json": NEW_SEARCH})
    with pytest.raises(SystemExit) as e:
        report.run(argparse.Namespace(check=True), root)
    assert e.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: docs/results.md and README.md differ")
    assert report.run(argparse.Namespace(check=False), root) == [report.RESULTS_MD, report.README]
    assert report.run(argparse.Namespace(check=True), root) == []
    # one committed number edited without regenerating: the check fails again
    edited = dict(NEW_SEARCH, max_stable_sparsity=0.2346)
    (root / "experiments/results/new/results.json").write_text(json.dumps(edited))
    assert report.stale(root) == [report.RESULTS_MD, report.README]


def test_bad_input_is_a_value_error(tmp_path):
    root = _repo(tmp_path, {"experiments/results/broken/results.json": "{not json"})
    with pytest.raises(ValueError, match="broken/results.json is not valid JSON"):
        report.generate(root)
    root = _repo(tmp_path / "b", {"experiments/results/new/results.json": NEW_SEARCH})
    (root / "README.md").write_text("# no markers\n")
    with pytest.raises(ValueError, match="no '<!-- results:begin -->'"):
        report.generate(root)
