"""The controller is a registered kind, not a string: one list, and no code compares controller names."""

import re
from pathlib import Path

import pytest

from compact_jax.tdmpc.controller import CONTROLLERS, controller_kind, controller_step, register_controller
from compact_jax.tdmpc.config import TDMPCConfig
from compact_jax.tdmpc.model import init_params

ROOT = Path(__file__).resolve().parents[1]


def test_the_kinds_say_what_they_read_and_whether_they_plan():
    assert CONTROLLERS == ("policy", "plan")
    policy, plan = controller_kind("policy"), controller_kind("plan")
    assert not policy.plans and plan.plans
    assert set(policy.components) == {"encoder", "pi"} < set(plan.components)
    assert plan.latency_reps < policy.latency_reps
    with pytest.raises(ValueError, match="unknown controller 'mode'"):
        controller_kind("mode")
    with pytest.raises(ValueError, match="registered already"):
        register_controller(policy)
    import jax

    cfg = TDMPCConfig.tiny()
    step = controller_step(cfg, init_params(cfg.model, jax.random.key(0)), "plan")
    assert step.plans and step.input_names == plan.input_names and step.output_names == plan.output_names


def test_no_code_compares_controller_names():
    """Every layer asks the kind (``controller_kind(name).plans``); only the registry names the kinds."""
    pattern = re.compile(r"""[=!]=\s*["'](plan|policy)["']|["'](plan|policy)["']\s*[=!]=""")
    found = [f"{path.relative_to(ROOT)}:{i}" for folder in ("compact_jax", "experiments", "benchmarks")
             for path in sorted((ROOT / folder).rglob("*.py"))
             for i, line in enumerate(path.read_text().splitlines(), 1) if pattern.search(line)]
    assert found == []
    defined = [str(path.relative_to(ROOT)) for folder in ("compact_jax", "experiments", "benchmarks")
               for path in sorted((ROOT / folder).rglob("*.py")) if re.search(r"^CONTROLLERS\s*=", path.read_text(), re.M)]
    assert defined == ["compact_jax/tdmpc/controller.py"]
