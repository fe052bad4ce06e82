"""``benchmarks.math_accuracy``: the element-wise functions the planner calls, in XLA and each exported runtime,
against float64 — none biased, the smooth ones within a few ulps."""

import json

import pytest

from benchmarks import math_accuracy


def test_every_runtime_computes_the_planners_functions_within_a_few_ulps_and_without_bias(tmp_path, capsys):
    out = tmp_path / "acc"
    math_accuracy.main(["--out", str(out), "--points", "4000", "--seed", "3"])
    result = json.loads((out / "math_accuracy.json").read_text())
    assert result["points"] == 4000 and set(result["functions"]) == set(math_accuracy.FUNCTIONS)
    for name, row in result["functions"].items():
        for runtime in ("xla", "onnx", "iree"):
            r = row[runtime]
            # a bias would move every plan the same way; rounding's mean is ~0 (4000 points: ±0.02 at most by chance)
            assert abs(r["mean_signed_ulp"]) < 0.25, (name, runtime, r)
            assert r["mean_abs_ulp"] < 1.0, (name, runtime, r)
            if name != "elu":  # ONNX Runtime's ELU is exp(x) − 1: near 0 the ulps of a tiny value, not an error
                assert r["max_ulp"] < 8.0, (name, runtime, r)
    printed = capsys.readouterr().out
    assert "error against float64 in float32 ulps" in printed and "rsqrt" in printed


def test_math_accuracy_rejects_bad_input_before_writing(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        math_accuracy.main(["--out", str(tmp_path / "bad"), "--points", "0"])
    assert e.value.code != 0 and "error: " in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
