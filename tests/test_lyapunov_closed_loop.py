"""The evaluation contract: V traces of closed-loop episodes scored through the dense reference encoder, real MJX."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from compact_jax.envs import PendulumSwingup
from compact_jax.lyapunov.closed_loop import (ActionPerturbation, closed_loop_v, encode, make_controller,
                                             population_closed_loop_v)
from compact_jax.lyapunov.data import equilibrium_latents
from compact_jax.lyapunov.metrics import stability_metrics
from compact_jax.lyapunov.model import LyapunovConfig, init_lyapunov, lyapunov_value
from compact_jax.tdmpc.config import TDMPCConfig
from compact_jax.tdmpc.model import init_params
from compact_jax.tdmpc.planner import policy_action

CFG = TDMPCConfig.tiny()
LYAP = LyapunovConfig.for_latent(CFG.model.latent_dim, hidden=(16,), features=8)
LENGTH = 6


def _constant_policy(ctrl_params, obs):
    del obs
    return ctrl_params


@pytest.fixture(scope="module")
def setup():
    env = PendulumSwingup()
    ref = init_params(CFG.model, jax.random.key(0))
    z_star, _ = equilibrium_latents(env, ref, CFG.model)
    v_variables = init_lyapunov(LYAP, jax.random.key(1), z_star)
    keys = jax.random.split(jax.random.key(2), 3)
    return env, ref, v_variables, keys


@pytest.mark.slow
def test_population_traces_are_per_controller_and_use_the_reference_encoder(setup):
    env, ref, v_variables, keys = setup
    others = [init_params(CFG.model, jax.random.key(10 + i)) for i in range(2)]
    kw = dict(env=env, cfg=CFG, lyap_cfg=LYAP, length=LENGTH)
    population = jax.tree.map(lambda *x: jnp.stack(x), ref, *others)
    pop = population_closed_loop_v(ref, population, v_variables, keys, **kw)
    compiled = population_closed_loop_v._cache_size()  # other tests may have compiled other shapes before
    assert pop.v.shape == (3, 3, LENGTH + 1) and pop.angle.shape == (3, 3, LENGTH + 1)
    assert pop.reward.shape == (3, 3, LENGTH)
    # Each controller's traces depend on it alone: reordering the population reorders the traces.
    swapped = jax.tree.map(lambda *x: jnp.stack(x), others[1], ref, others[0])
    again = population_closed_loop_v(ref, swapped, v_variables, keys, **kw)
    for i, j in ((0, 1), (1, 2), (2, 0)):
        np.testing.assert_allclose(np.asarray(again.v[j]), np.asarray(pop.v[i]), rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(np.asarray(again.angle[j]), np.asarray(pop.angle[i]), atol=1e-6)
    # Step 0 is the reset state of each key, the same for every controller, scored by the *reference* encoder.
    starts = jax.vmap(lambda k: env.reset(jax.random.split(k)[0]))(keys)
    v0 = lyapunov_value(LYAP, v_variables, encode(CFG.model, ref, starts.obs))
    for p in range(3):
        np.testing.assert_allclose(np.asarray(pop.v[p, :, 0]), np.asarray(v0), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(pop.angle[p, :, 0]), np.asarray(starts.info["angle"]), atol=1e-6)
    # Different controllers act differently, so their later states differ.
    assert not np.allclose(np.asarray(pop.angle[0, :, -1]), np.asarray(pop.angle[2, :, -1]))
    # Metrics batch over the population axis.
    agg = stability_metrics(pop.v, pop.angle, pop.reward)["aggregate"]
    assert agg["violations"].shape == (3,) and agg["all_stable"].shape == (3,)
    # A second population of the same shape (the swapped one) reused the compiled rollout.
    assert population_closed_loop_v._cache_size() == compiled


@pytest.mark.slow
def test_policy_controller_follows_the_policy_and_the_planner_runs(setup):
    env, ref, v_variables, keys = setup
    act, carry = make_controller(ref, CFG, "policy")
    state = jax.jit(env.reset)(jax.random.key(5))  # jitted: eagerly, reset compiles op by op (~20 s)
    action, _ = jax.jit(act)(carry, state, jax.random.key(6))
    np.testing.assert_allclose(np.asarray(action), np.asarray(policy_action(ref, state.obs, CFG)))
    planned = closed_loop_v(ref, ref, v_variables, keys[:1], env=env, cfg=CFG, lyap_cfg=LYAP, controller="plan",
                            length=2)
    assert planned.v.shape == (1, 3) and bool(jnp.all(jnp.isfinite(planned.v)))
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller(ref, CFG, "random")
    # A custom policy (e.g. masked, over shared weights) replaces TD-MPC's in the policy controller only.
    act, _ = make_controller(jnp.full((1,), 0.25), CFG, "policy", policy_fn=_constant_policy)
    np.testing.assert_allclose(np.asarray(act((), state, jax.random.key(0))[0]), [0.25])
    with pytest.raises(ValueError, match="'policy' controller only"):
        make_controller(ref, CFG, "plan", policy_fn=_constant_policy)


def test_action_perturbations_flip_drop_and_add_noise():
    step = lambda t: jnp.asarray(t, jnp.int32)  # noqa: E731
    a, key = jnp.array([0.6]), jax.random.key(0)
    assert float(ActionPerturbation.none()(a, step(100), key)[0]) == pytest.approx(0.6)
    flip = ActionPerturbation.flip(3)
    assert float(flip(a, step(2), key)[0]) == pytest.approx(0.6) and float(flip(a, step(3), key)[0]) == pytest.approx(-0.6)
    drop = ActionPerturbation.drop(3)
    assert float(drop(a, step(2), key)[0]) == pytest.approx(0.6) and float(drop(a, step(3), key)[0]) == 0.0
    noisy = jax.vmap(lambda k: ActionPerturbation.noise(0.5)(a, step(0), k))(jax.random.split(key, 2000))
    assert bool(jnp.all(jnp.abs(noisy) <= 1.0)) and 0.3 < float(jnp.std(noisy)) < 0.5  # clipped at 1


@pytest.mark.slow
def test_perturbed_population_member_matches_its_own_rollout(setup):
    """A dropped controller (zero torque from step 0) in a population equals a zero-torque policy run alone."""
    env, ref, v_variables, keys = setup
    kw = dict(env=env, cfg=CFG, lyap_cfg=LYAP, length=LENGTH)
    population = jax.tree.map(lambda x: jnp.stack([x, x]), ref)
    perturbation = jax.tree.map(lambda *x: jnp.stack(x), ActionPerturbation.none(), ActionPerturbation.drop(0))
    pop = population_closed_loop_v(ref, population, v_variables, keys, perturbation=perturbation, **kw)
    zero = closed_loop_v(ref, jnp.zeros((1,)), v_variables, keys, policy_fn=_constant_policy, **kw)
    alone = closed_loop_v(ref, ref, v_variables, keys, **kw)
    np.testing.assert_allclose(np.asarray(pop.angle[1]), np.asarray(zero.angle), atol=1e-6)
    np.testing.assert_allclose(np.asarray(pop.angle[0]), np.asarray(alone.angle), atol=1e-6)
    assert pop.velocity.shape == pop.angle.shape


def test_equilibrium_latent_has_zero_v(setup):
    env, ref, v_variables, _ = setup
    z_up, z_down = equilibrium_latents(env, ref, CFG.model)
    assert float(lyapunov_value(LYAP, v_variables, z_up)) == 0.0
    assert float(lyapunov_value(LYAP, v_variables, z_down)) > 0.0
