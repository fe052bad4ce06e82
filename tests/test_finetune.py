"""Fine-tuning after pruning (compact_jax.search.finetune, experiments.finetune): DAgger distillation of a dense
agent into a compacted one, exact resume, and the CLI on the shipped agent."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from compact_jax.envs import PendulumSwingup
from compact_jax.pruning import PruningPlan, compact, find_groups
from compact_jax.search.closed_loop import told_closed_loop_fn, told_example_inputs
from compact_jax.search.compacted import compacted_agent, load_pruned_agent, save_pruned_agent
from compact_jax.search.calibration import dense_observations
from compact_jax.search.finetune import (FinetuneCheckpoint, FinetuneConfig, collection_keys, distillation_loss,
                                         finetune, init_state)
from compact_jax.search.problem import searched_groups
from compact_jax.tdmpc.checkpoint import load_agent
from compact_jax.tdmpc.config import TDMPCConfig
from compact_jax.tdmpc.model import TOLD, init_params
from experiments import finetune as finetune_cli

CFG = TDMPCConfig.tiny()


@pytest.fixture(scope="module")
def tiny_pair():
    """A random tiny teacher and its compacted student (half of every unit the policy reads gone)."""
    teacher = init_params(CFG.model, jax.random.key(0))
    groups = find_groups(told_closed_loop_fn(TOLD(CFG.model)), teacher, *told_example_inputs(CFG.model))
    c = np.zeros(len(groups), np.float32)
    for name in searched_groups(groups, "policy"):
        c[groups.index(name)] = 0.5
    small_cfg, small = compacted_agent(CFG, teacher, groups, c)
    return teacher, small_cfg, small


def test_distillation_learns_and_resumes_exactly(tiny_pair, tmp_path):
    teacher, small_cfg, small = tiny_pair
    env = PendulumSwingup()
    config = FinetuneConfig(steps=6, batch_size=16, learning_rate=1e-3, collect_every=3, episodes_per_collect=2,
                            buffer_episodes=4, checkpoint_every=3)
    full, log = finetune(small_cfg, small, CFG, teacher, env, config, seed=1, progress=False)
    assert [r["step"] for r in log["rows"]] == [3, 6]
    # a run stopped after 3 steps and resumed to 6 retraces the uninterrupted one
    ckpt = FinetuneCheckpoint(tmp_path / "ckpt", small_cfg, env.config.integrator, {"test": 1})
    finetune(small_cfg, small, CFG, teacher, env, dataclasses.replace(config, steps=3), seed=1,
             checkpoint=ckpt, progress=False)
    resumed, log2 = finetune(small_cfg, small, CFG, teacher, env, config, seed=1, checkpoint=ckpt, resume=True,
                             progress=False)
    for a, b in zip(jax.tree.leaves(full), jax.tree.leaves(resumed)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert [r["step"] for r in log2["rows"]] == [3, 6]
    with pytest.raises(ValueError, match="other settings"):
        FinetuneCheckpoint(tmp_path / "ckpt", small_cfg, env.config.integrator, {"test": 2}).load(
            init_state(small, env, config))
    # the loss falls on the first collection (the teacher's states): the student moves toward the teacher
    obs, _ = dense_observations(teacher, collection_keys(1, 0, 2), env=env, cfg=CFG)
    kw = dict(student_cfg=small_cfg, teacher_cfg=CFG, controller="policy", latent_weight=config.latent_weight)
    before = float(distillation_loss(small, teacher, obs, None, **kw)[0])
    after = float(distillation_loss(full, teacher, obs, None, **kw)[0])
    assert after < before


def test_the_plan_loss_distils_every_head(tiny_pair):
    teacher, small_cfg, small = tiny_pair
    obs = jax.random.randint(jax.random.key(3), (8, 28, 28, 9), 0, 256).astype(np.uint8)
    actions = jax.random.uniform(jax.random.key(4), (8, 1), minval=-1, maxval=1)
    loss, terms = distillation_loss(small, teacher, obs, actions, student_cfg=small_cfg, teacher_cfg=CFG,
                                    controller="plan", latent_weight=1.0)
    assert set(terms) == {"action", "latent", "next", "reward", "q1", "q2"}
    assert np.isfinite(float(loss))
    same, _ = distillation_loss(teacher, teacher, obs, actions, student_cfg=CFG, teacher_cfg=CFG, controller="plan",
                                latent_weight=1.0)
    assert float(same) == 0.0


@pytest.mark.slow
def test_finetune_cli_on_the_shipped_agent(tmp_path, capsys):
    cfg, params = load_agent()
    groups = find_groups(told_closed_loop_fn(TOLD(cfg.model)), params, *told_example_inputs(cfg.model))
    c = np.zeros(len(groups), np.float32)
    c[groups.index("pi/Dense_1")] = 0.5
    small_cfg, small = compacted_agent(cfg, params, groups, c)
    model = save_pruned_agent(tmp_path / "pruned", small_cfg, small, PruningPlan(groups, tuple(map(float, c))),
                              integrator="rk4", source=None)
    out = tmp_path / "ft"
    argv = ["--model", str(model), "--out", str(out), "--steps", "2", "--max-verify-episodes", "2", "--risk", "0.9",
            "--verdict", "tiny",
            "--finetune-batch-size", "8", "--finetune-collect-every", "1", "--no-progress"]
    with pytest.raises(SystemExit, match="pass --teacher"):  # the model records no teacher
        finetune_cli.main(argv)
    from compact_jax.tdmpc.checkpoint import default_checkpoint_path

    result = finetune_cli.main(argv + ["--teacher", str(default_checkpoint_path())])
    written = json.loads((out / "results.json").read_text())
    assert written["finetune"]["steps"] == 2 and {"before", "after"} <= set(written["finetune"])
    for side in ("before", "after"):  # the same verification starts on both sides, the dense loop beside
        assert written["finetune"][side]["dense"]["return_mean"] == written["dense_return_mean"]
        assert written["finetune"][side]["episodes"] <= 2 and written["finetune"][side]["stream"] == "verification"
    assert (out / "finetune.png").stat().st_size > 0
    tuned_cfg, tuned, plan = load_pruned_agent(out / "model")
    assert tuned_cfg == small_cfg and plan.coefficients == tuple(map(float, c))
    assert any(not np.array_equal(np.asarray(a), np.asarray(b))
               for a, b in zip(jax.tree.leaves(tuned), jax.tree.leaves(compact(groups, params, c)[0])))
    assert result["return_mean"] == written["return_mean"]
    with pytest.raises(SystemExit, match="pass --resume"):
        finetune_cli.main(argv + ["--teacher", str(default_checkpoint_path())])
