"""The population sharded over devices: the same numbers as one device evaluating the same blocks, padding that
changes nothing, and the same CMA-ES search on 2 devices and on 1 — with an evaluator in small (the population's
masked params and their MPPI plans; the closed-loop evaluator compiles for longer than a test may take, and
``in_blocks`` treats every evaluator alike).

Runs in a subprocess with two forced XLA:CPU host devices (the device count is fixed when JAX starts)."""

import os
import subprocess
import sys

import pytest

from compact_jax.search.sharding import block_size, in_blocks

SCRIPT = r"""
import dataclasses
import jax, jax.numpy as jnp, numpy as np
from compact_jax.pruning import find_groups, masked_params, rank, sparsity
from compact_jax.search.closed_loop import told_closed_loop_fn, told_example_inputs
from compact_jax.search.cmaes import SearchConfig, run_cmaes
from compact_jax.search.objective import Objective
from compact_jax.search.problem import searched_groups
from compact_jax.search.sharding import in_blocks
from compact_jax.search.space import SearchSpace
from compact_jax.tdmpc.config import TDMPCConfig
from compact_jax.tdmpc.model import TOLD, init_params
from compact_jax.tdmpc.planner import init_planner_state, plan

assert len(jax.devices()) == 2, jax.devices()
cfg = TDMPCConfig.tiny()
params = init_params(cfg.model, jax.random.key(0))  # + noise: TD-MPC zero-initialises the reward and Q heads
params = jax.tree.map(lambda x, k: x + 0.3 * jax.random.normal(k, x.shape), params,
                      jax.tree.unflatten(jax.tree.structure(params),
                                         list(jax.random.split(jax.random.key(4), len(jax.tree.leaves(params))))))
groups = rank(find_groups(told_closed_loop_fn(TOLD(cfg.model)), params, *told_example_inputs(cfg.model)), params, "l2")
space = SearchSpace.of(groups, searched_groups(groups, "plan"), 0.9)
obs = jax.random.randint(jax.random.key(5), (3, *cfg.model.obs_shape), 0, 256).astype(jnp.uint8)
keys = jax.random.split(jax.random.key(6), 3)


def evaluate(c):
    # the search's evaluation in small: the population's masked params, and the MPPI planner of each on 3 frames;
    # like evaluate.make_evaluator's, a function of c closing over arrays (in_blocks lifts them into arguments)
    population = jax.vmap(lambda ci: masked_params(groups, params, ci))(c)
    act = lambda p: jax.vmap(lambda o, k: plan(p, o, init_planner_state(cfg), k, cfg)[0][0])(obs, keys)
    actions = jax.vmap(act)(population)
    s = jax.vmap(lambda ci: sparsity(groups, params, ci))(c)
    settled = (jnp.abs(actions) < 0.5).mean(axis=1)
    return {"c": c, "sparsity": s, "actions": actions,
            "aggregate": {"stable_fraction": settled, "all_stable": settled >= 1.0, "final_v_mean": 1.0 - settled,
                          "sum_increase": jnp.abs(actions).sum(axis=1), "return_mean": 1000.0 * (1.0 - s)}}


c = np.asarray(space.coefficients(jax.random.normal(jax.random.key(3), (6, space.dim))))

def same(a, b):
    jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)), a, b)

sharded, one_device = in_blocks(evaluate, 2), in_blocks(evaluate, 2, devices=jax.devices()[:1])
out = sharded(c[:5])  # 5 controllers in 2 blocks of 3: the last block padded
assert out["actions"].shape == (5, 3)
assert any(a.devices() == {jax.devices()[1]} for a in jax.live_arrays())  # the second device holds a block's inputs
same(out, one_device(c[:5]))
other = np.concatenate([c[:5], c[:1]])  # another sixth controller where the padding was: the five are unchanged
same(out, jax.tree.map(lambda x: x[:5], sharded(other)))
assert len(np.unique(out["actions"])) > 5  # the controllers do differ

config = SearchConfig(population=6, generations=3, episodes=1, blocks=2)
runs = [run_cmaes(evaluate, space, Objective.max_sparsity(), config, 0, np.full(space.dim, 0.2), progress=False,
                  devices=devices) for devices in (None, jax.devices()[:1])]  # on 2 devices, then on 1
strip = lambda s: [dataclasses.replace(r, wall_s=0.0) for r in s.rows]
assert strip(runs[0]) == strip(runs[1]) and runs[0].evaluated == runs[1].evaluated
assert runs[0].best == runs[1].best and runs[0].candidates == runs[1].candidates
print("OK")
"""


def test_block_size_and_one_block_is_the_evaluator_itself():
    assert [block_size(p, 2) for p in (4, 5, 6)] == [2, 3, 3]
    evaluate = lambda c: {"c": c}  # noqa: E731
    assert in_blocks(evaluate, 1) is evaluate
    with pytest.raises(ValueError, match="blocks"):
        in_blocks(evaluate, 0)


@pytest.mark.slow
def test_sharded_population_equals_one_device_and_padding_changes_nothing():
    env = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2",
           "JAX_PLATFORMS": "cpu"}
    run = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0 and run.stdout.strip().endswith("OK"), run.stderr[-3000:]
