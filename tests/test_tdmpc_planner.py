"""MPPI planner: ranges, warm start, preference for the better action, an elite draw that rounding cannot flip,
vmap over controllers, one compile, bfloat16 matmuls."""

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from compact_jax.tdmpc.config import TDMPCConfig
from compact_jax.tdmpc.model import TOLD, init_params, rounded_dot_general
from compact_jax.tdmpc.planner import elite_indices, init_planner_state, plan, policy_action

CFG = TDMPCConfig.tiny()


def _obs(key, batch=()):
    return jax.random.randint(key, (*batch, *CFG.model.obs_shape), 0, 256).astype(jnp.uint8)


def _reward_is(sign: float):
    """Params whose reward is a monotone function of ``sign * a`` (dynamics and Q as initialised: Q = 0)."""
    params = init_params(CFG.model, jax.random.key(0))
    r = jax.tree.map(jnp.zeros_like, params["params"]["reward"])
    latent = CFG.model.latent_dim
    r["Dense_0"]["kernel"] = r["Dense_0"]["kernel"].at[latent, 0].set(sign)  # unit 0 = sign * a
    r["Dense_1"]["kernel"] = r["Dense_1"]["kernel"].at[0, 0].set(1.0)
    r["Dense_2"]["kernel"] = r["Dense_2"]["kernel"].at[0, 0].set(1.0)  # R = elu(elu(sign * a))
    return {"params": {**params["params"], "reward": r}}


def test_plan_returns_actions_in_range_and_warm_starts():
    params = init_params(CFG.model, jax.random.key(1))
    state = init_planner_state(CFG)
    assert state.mean.shape == (CFG.planner.horizon, CFG.model.action_dim) and bool(state.first)
    for i in range(3):
        action, state = plan(params, _obs(jax.random.key(i)), state, jax.random.key(10 + i), CFG, explore=True)
        assert action.shape == (CFG.model.action_dim,)
        assert jnp.all(jnp.abs(action) <= 1.0)
        assert not bool(state.first)
    # A shorter (scheduled) horizon keeps the state's shape and leaves the unused tail at zero.
    _, short = plan(params, _obs(jax.random.key(5)), state, jax.random.key(6), CFG, horizon=1, min_std=0.5)
    assert short.mean.shape == state.mean.shape
    np.testing.assert_array_equal(np.asarray(short.mean[1:]), 0.0)


def test_planner_prefers_the_better_action():
    cfg = CFG.replace(planner=CFG.planner.__class__(horizon=3, iterations=4, num_samples=64, num_pi_trajs=4,
                                                    num_elites=8))
    obs, state = _obs(jax.random.key(2)), init_planner_state(cfg)
    for sign in (1.0, -1.0):
        actions = [float(plan(_reward_is(sign), obs, state, jax.random.key(k), cfg)[0][0]) for k in range(5)]
        assert sign * np.mean(actions) > 0.7, (sign, actions)


def test_a_rounding_swap_of_two_near_tied_elites_does_not_change_the_drawn_sequence():
    """The planner's last step (elites, weights exp(τ(V − V_max)), one categorical draw) must map every key to the
    same sequence whether two near-tied values round one way or the other, as they do between JAX and ONNX Runtime."""
    k, temperature = 16, 0.5
    value = jax.random.normal(jax.random.key(3), (128,)) * 3.0
    ranked = np.argsort(-np.asarray(value))
    i, j = int(ranked[4]), int(ranked[9])  # two elites, made near-tied in both orders
    base = value.at[i].set(value[ranked[6]] + 1e-6).at[j].set(value[ranked[6]] + 2e-6)
    swapped = base.at[i].set(base[j]).at[j].set(base[i])

    def drawn(v, key):
        idx = elite_indices(v, k)
        np.testing.assert_array_equal(np.sort(np.asarray(jax.lax.top_k(v, k)[1])), np.asarray(idx))
        log_w = temperature * (v[idx] - v[idx].max())
        return int(idx[jax.random.categorical(key, log_w)])

    keys = jax.random.split(jax.random.key(4), 400)
    a = [drawn(base, key) for key in keys]
    assert a == [drawn(swapped, key) for key in keys]
    assert {i, j} <= set(a)  # the test draws both near-tied elites, so their positions matter


def test_vmap_over_a_population_of_controllers_equals_a_loop_and_compiles_once():
    pop = 3
    members = [init_params(CFG.model, jax.random.key(30 + i)) for i in range(pop)]
    population = jax.tree.map(lambda *xs: jnp.stack(xs), *members)
    obs = _obs(jax.random.key(4), (pop,))
    states = init_planner_state(CFG, (pop,))
    keys = jax.random.split(jax.random.key(5), pop)
    batched = jax.jit(jax.vmap(partial(plan, cfg=CFG)))
    actions, new_states = batched(population, obs, states, keys)
    for i in range(pop):
        state_i = jax.tree.map(lambda x: x[i], states)
        a_i, s_i = plan(members[i], obs[i], state_i, keys[i], CFG)
        np.testing.assert_allclose(np.asarray(actions[i]), np.asarray(a_i), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(new_states.mean[i]), np.asarray(s_i.mean), rtol=1e-5, atol=1e-5)
    # Other controllers and observations of the same shapes reuse the compiled function.
    other = jax.tree.map(lambda x: x * 0.5, population)
    batched(other, _obs(jax.random.key(6), (pop,)), new_states, keys)
    assert batched._cache_size() == 1


def test_vmap_over_environments_with_shared_params_and_policy_action():
    params = init_params(CFG.model, jax.random.key(7))
    obs = _obs(jax.random.key(8), (4,))
    keys = jax.random.split(jax.random.key(9), 4)
    actions, states = jax.vmap(partial(plan, cfg=CFG), in_axes=(None, 0, 0, 0))(
        params, obs, init_planner_state(CFG, (4,)), keys)
    assert actions.shape == (4, CFG.model.action_dim) and states.mean.shape[0] == 4
    pi = policy_action(params, obs, CFG)
    assert pi.shape == (4, CFG.model.action_dim) and jnp.all(jnp.abs(pi) <= 1.0)



def test_bfloat16_matmuls_round_the_mlps_operands_but_not_the_encoders():
    x = jax.random.normal(jax.random.key(13), (4, 51))
    w = jax.random.normal(jax.random.key(14), (51, 16))
    for dtype in (jnp.bfloat16, jnp.float16):
        rounded = x.astype(dtype).astype(jnp.float32) @ w.astype(dtype).astype(jnp.float32)
        got = rounded_dot_general(x, w, (((1,), (0,)), ((), ())), operand_dtype=dtype)
        np.testing.assert_allclose(np.asarray(got), np.asarray(rounded), rtol=1e-6, atol=1e-6)
    params, obs = init_params(CFG.model, jax.random.key(11)), _obs(jax.random.key(12), (2,))
    exact, bf16 = TOLD(CFG.model), TOLD(CFG.model, matmul="bfloat16")
    z = exact.apply(params, obs, method=TOLD.encode)
    np.testing.assert_array_equal(np.asarray(bf16.apply(params, obs, method=TOLD.encode)), np.asarray(z))
    a = jnp.full((2, 1), 0.3)
    z_exact, z_bf16 = exact.apply(params, z, a, method=TOLD.next)[0], bf16.apply(params, z, a, method=TOLD.next)[0]
    assert not np.array_equal(np.asarray(z_bf16), np.asarray(z_exact))  # the MLP's products are rounded ...
    np.testing.assert_allclose(np.asarray(z_bf16), np.asarray(z_exact), atol=0.05)  # ... to bfloat16 only
    # What makes it fast on a GPU: the hidden activations are stored in 16 bits; the outputs stay float32.
    for matmul, dtype in (("bfloat16", jnp.bfloat16), ("float16", jnp.float16)):
        reduced = TOLD(CFG.model, matmul=matmul)
        for method, args, component in ((TOLD.next, (z, a), "dynamics"), (TOLD.Q, (z, a), "q1"),
                                         (TOLD.pi, (z,), "pi")):
            jaxpr = jax.make_jaxpr(lambda *xs: reduced.apply(params, *xs, method=method))(*args)
            layers = {(e.outvars[0].aval.shape[-1], e.outvars[0].aval.dtype) for e in jaxpr.eqns
                      if e.primitive.name == "custom_vmap_call"}  # the hidden layers (tdmpc.hidden_layer)
            hidden = CFG.model.width(f"{component}/Dense_0")
            assert layers == {(hidden, np.dtype(dtype))}, layers
            assert all(o.dtype == jnp.float32 for o in jaxpr.out_avals), (component, jaxpr.out_avals)
    z16 = TOLD(CFG.model, matmul="float16").apply(params, z, a, method=TOLD.next)[0]
    np.testing.assert_allclose(np.asarray(z16), np.asarray(z_exact), atol=0.01)  # float16: 3 more mantissa bits
    cfg = CFG.replace(planner=dataclasses.replace(CFG.planner, matmul="bfloat16", horizon=3, iterations=4,
                                                  num_samples=64, num_pi_trajs=4, num_elites=8))
    for sign in (1.0, -1.0):  # and the planner still finds the better action
        actions = [float(plan(_reward_is(sign), obs[0], init_planner_state(cfg), jax.random.key(k), cfg)[0][0])
                   for k in range(3)]
        assert sign * np.mean(actions) > 0.7, (sign, actions)
    with pytest.raises(ValueError, match="matmul"):
        dataclasses.replace(CFG.planner, matmul="float8")


def _plan_recomputing_policy_sequences(params, obs, key, cfg):
    """TD-MPC's own loop (first step of an episode, no exploration): every iteration rolls out all
    ``num_samples + num_pi_trajs`` sequences again, the policy's included."""
    from compact_jax.tdmpc.planner import sequence_values

    pc, model = cfg.planner, TOLD(cfg.model)
    n, h, adim = pc.num_samples, pc.horizon, cfg.model.action_dim
    k_pi, k_iters, k_pick, _ = jax.random.split(key, 4)
    z = model.apply(params, obs, method=TOLD.encode)

    def pi_body(zt, k):
        a = model.apply(params, zt, pc.min_std, k, method=TOLD.pi)
        return model.apply(params, zt, a, method=TOLD.next)[0], a

    _, pi_actions = jax.lax.scan(pi_body, jnp.broadcast_to(z, (pc.num_pi_trajs, z.shape[-1])),
                                 jax.random.split(k_pi, h))
    mean, std = jnp.zeros((h, adim)), jnp.full((h, adim), pc.max_std)
    for k in jax.random.split(k_iters, pc.iterations):
        k_sample, k_value = jax.random.split(k)
        actions = jnp.clip(mean[:, None] + std[:, None] * jax.random.normal(k_sample, (h, n, adim)), -1.0, 1.0)
        actions = jnp.concatenate([actions, pi_actions], axis=1)
        value = jnp.nan_to_num(sequence_values(params, z, actions, k_value, cfg), nan=0.0)
        idx = elite_indices(value, pc.num_elites)
        score = jnp.exp(pc.temperature * (value[idx] - value[idx].max()))
        score = score / score.sum()
        w, elites = score[None, :, None], actions[:, idx]
        new_mean = jnp.sum(w * elites, axis=1) / (score.sum() + 1e-9)
        std = jnp.clip(jnp.sqrt(jnp.sum(w * (elites - new_mean[:, None]) ** 2, axis=1) / (score.sum() + 1e-9)),
                       pc.min_std, pc.max_std)
        mean = pc.momentum * mean + (1.0 - pc.momentum) * new_mean
    return elites[0, jax.random.categorical(k_pick, jnp.log(score))], mean


def test_the_policy_sequences_rolled_out_once_plan_as_recomputing_them_each_iteration():
    """``plan`` rolls the policy's sequences through the latent dynamics once per plan, not once per iteration
    (their actions and start are the same in every iteration): it must plan what TD-MPC's loop plans."""
    # every sequence an elite, so each one's value moves the planning mean; reward and Q made non-zero
    cfg = CFG.replace(planner=dataclasses.replace(CFG.planner, num_elites=CFG.planner.num_samples
                                                  + CFG.planner.num_pi_trajs))
    params = init_params(cfg.model, jax.random.key(21))
    params = jax.tree.map(lambda x: x + 0.3 * jax.random.normal(jax.random.key(22), x.shape), params)
    for i in range(3):
        obs, key = _obs(jax.random.key(30 + i)), jax.random.key(40 + i)
        action, state = plan(params, obs, init_planner_state(cfg), key, cfg)
        want_action, want_mean = _plan_recomputing_policy_sequences(params, obs, key, cfg)
        np.testing.assert_allclose(np.asarray(state.mean), np.asarray(want_mean), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(np.asarray(action), np.asarray(want_action), rtol=1e-5, atol=1e-6)
