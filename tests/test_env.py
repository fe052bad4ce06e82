"""The MJX pendulum swing-up: physics, reward, rendering, batching, determinism, bad input, scripted baseline."""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from compact_jax.envs import PendulumConfig, PendulumSwingup
from compact_jax.envs.pendulum import INTEGRATORS, pendulum_xml
from compact_jax.envs.rollout import episode, feedback
from compact_jax.envs.scripted import ScriptedController


@pytest.fixture(scope="module")
def env():
    return PendulumSwingup()


@pytest.fixture(scope="module")
def jstep(env):
    return jax.jit(env.step)


@pytest.fixture(scope="module")
def jreset(env):
    return jax.jit(env.reset)


@pytest.fixture(scope="module")
def jreset_to(env):
    # jitted: run eagerly, reset_to (physics forward + ray-cast rendering) compiles op by op, ~20 s on 2 cores
    return jax.jit(env.reset_to)


def _energy(qpos, qvel):
    inertia = 0.25 + 0.4 * 0.05**2
    return 0.5 * inertia * qvel**2 + 9.81 * 0.5 * np.cos(qpos)


def test_energy_is_conserved_without_damping_or_torque_under_rk4():
    # RK4 option only: MuJoCo's semi-implicit Euler (the default, dm_control's) drifts by several % in a second.
    cfg = PendulumConfig(damping=0.0, integrator="rk4")
    model = mjx.put_model(mujoco.MjModel.from_xml_string(pendulum_xml(cfg)), impl="jax")
    data = mjx.make_data(model).replace(qpos=jnp.array([2.0]), qvel=jnp.array([0.5]))

    def body(d, _):
        d = mjx.step(model, d)
        return d, (d.qpos[0], d.qvel[0])

    _, (qpos, qvel) = jax.jit(lambda d: jax.lax.scan(body, d, None, length=int(1.0 / cfg.timestep)))(data)
    e0 = _energy(2.0, 0.5)
    energy = _energy(np.asarray(qpos), np.asarray(qvel))
    assert np.max(np.abs(energy - e0)) <= 0.01 * abs(e0)
    # and the pendulum really moved (not a frozen simulation)
    assert np.ptp(np.asarray(qpos)) > 0.5


def test_torque_limit_holds(env, jstep, jreset_to):
    # A huge command is clipped to ±1 N·m: the same motion as a command of exactly 1.
    state = jreset_to(jnp.array(math.pi), jnp.array(0.0))
    big = jstep(state, jnp.array([50.0]))
    one = jstep(state, jnp.array([1.0]))
    np.testing.assert_allclose(big.data.qvel, one.data.qvel, rtol=0, atol=0)
    assert float(big.data.actuator_force[0]) == pytest.approx(1.0)
    # Held at 90°, gravity (4.9 N·m) beats the full torque: it falls.
    s = jreset_to(jnp.array(math.pi / 2), jnp.array(0.0))
    for _ in range(3):
        s = jstep(s, jnp.array([-1.0]))
    assert float(s.info["angle"]) > math.pi / 2


def test_reward_is_one_upright_and_zero_at_nine_degrees(env, jstep, jreset_to):
    up = jstep(jreset_to(jnp.array(0.0), jnp.array(0.0)), jnp.array([0.0]))
    # the upright rest state is an equilibrium: 8 of 8 physics steps are within 8°
    assert float(up.reward) == 8.0
    assert float(env.upright(jnp.deg2rad(7.9))) == 1.0
    assert float(env.upright(jnp.deg2rad(9.0))) == 0.0
    assert float(env.upright(jnp.deg2rad(-9.0))) == 0.0
    down = jstep(jreset_to(jnp.array(math.pi), jnp.array(0.0)), jnp.array([0.0]))
    assert float(down.reward) == 0.0


def _pole_pixels(frame):
    background = np.asarray(PendulumConfig().background_rgb, np.uint8)
    return np.argwhere(np.any(frame != background, axis=-1))


def test_rendering_follows_the_angle(env):
    obs_up = np.asarray(env.render_state(0.0))
    obs_right = np.asarray(env.render_state(math.pi / 2))
    assert obs_up.shape == (28, 28, 9) and obs_up.dtype == np.uint8
    up, right = _pole_pixels(obs_up[..., :3]), _pole_pixels(obs_right[..., :3])
    centre = 13.5
    # upright: the pole is above the hinge (small row index); at +90° it points right (large column index)
    assert up[:, 0].mean() < centre - 3 and abs(up[:, 1].mean() - centre) < 1.5
    assert right[:, 1].mean() > centre + 3 and abs(right[:, 0].mean() - centre) < 1.5
    # the pole is at least 2 px wide: rows through the upright pole's shaft have >= 2 coloured pixels
    shaft_rows = [r for r in range(4, 12)]
    widths = [int(np.sum(np.any(obs_up[r, :, :3] != obs_up[0, 0, :3], axis=-1))) for r in shaft_rows]
    assert min(widths) >= 2
    # pole and background differ in colour, and the three stacked frames of a reset are identical
    assert len(np.unique(obs_up[..., :3].reshape(-1, 3), axis=0)) >= 2
    np.testing.assert_array_equal(obs_up[..., :3], obs_up[..., 6:9])


def test_consecutive_frames_differ_while_swinging(env, jstep, jreset_to):
    state = jreset_to(jnp.array(1.0), jnp.array(0.0))
    for _ in range(3):
        state = jstep(state, jnp.array([0.0]))
    obs = np.asarray(state.obs)
    assert np.any(obs[..., 0:3] != obs[..., 3:6])
    assert np.any(obs[..., 3:6] != obs[..., 6:9])
    # the newest frame is the render of the current pose
    np.testing.assert_array_equal(obs[..., 6:9], np.asarray(jax.jit(env.render)(state.data)))


def test_batched_reset_and_step_shapes(env):
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    states = jax.jit(jax.vmap(env.reset))(keys)
    assert states.obs.shape == (4, 28, 28, 9)
    assert states.reward.shape == (4,) and states.done.shape == (4,)
    out = jax.jit(jax.vmap(env.step))(states, jnp.zeros((4, 1)))
    assert out.obs.shape == (4, 28, 28, 9)
    assert out.info["step"].tolist() == [1, 1, 1, 1]
    angles = np.asarray(states.info["angle"])
    assert np.all((angles >= -math.pi) & (angles < math.pi)) and len(np.unique(angles)) == 4
    assert np.all(np.asarray(states.info["angular_velocity"]) == 0.0)


def test_same_seed_same_episode(env):
    ctrl = ScriptedController(env.config)
    run = jax.jit(lambda k: episode(env, feedback(ctrl), None, k, length=20))
    r1, t1 = run(jax.random.PRNGKey(3))
    r2, t2 = run(jax.random.PRNGKey(3))
    r3, t3 = run(jax.random.PRNGKey(4))
    np.testing.assert_array_equal(np.asarray(t1["angle"]), np.asarray(t2["angle"]))
    assert not np.array_equal(np.asarray(t1["angle"]), np.asarray(t3["angle"]))


def test_wrong_action_shape_is_a_clear_error(env, jreset):
    state = jreset(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"shape \(1,\)"):
        env.step(state, jnp.zeros((2,)))
    with pytest.raises(ValueError, match="vmap"):
        env.step(state, jnp.zeros(()))


def test_nan_action_flags_done_without_poisoning_the_batch(env, jstep):
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(1), 3))
    actions = jnp.array([[0.5], [jnp.nan], [-0.5]])
    out = jax.jit(jax.vmap(env.step))(states, actions)
    assert out.done.tolist() == [0.0, 1.0, 0.0]
    assert out.info["invalid_action"].tolist() == [0, 1, 0]
    assert float(out.reward[1]) == 0.0
    # the bad env keeps its (finite) physics state; the others are untouched by it
    np.testing.assert_array_equal(np.asarray(out.data.qpos[1]), np.asarray(states.data.qpos[1]))
    assert np.all(np.isfinite(np.asarray(out.data.qpos)))
    alone = jstep(jax.tree.map(lambda x: x[0], states), jnp.array([0.5]))
    np.testing.assert_array_equal(np.asarray(out.data.qpos[0]), np.asarray(alone.data.qpos))


@pytest.mark.parametrize("integrator", list(INTEGRATORS))
def test_scripted_controller_swings_up(integrator):
    # Designed on each integrator's own discrete dynamics: it swings up under both (100 starts: README).
    env = PendulumSwingup(PendulumConfig(integrator=integrator))
    ctrl = ScriptedController(env.config)
    run = jax.jit(jax.vmap(lambda k: episode(env, feedback(ctrl), None, k)[0]))
    returns = np.asarray(run(jax.random.split(jax.random.PRNGKey(0), 20)))
    assert returns.mean() >= 700, returns


def test_scripted_controller_can_be_built_while_tracing():
    # lyapunov.data builds it inside a jitted collection; its LQR design must not see tracers
    built_inside = jax.jit(lambda a, w: ScriptedController(PendulumConfig()).action(a, w))
    outside = ScriptedController(PendulumConfig())
    for angle, velocity in ((0.1, 0.0), (3.0, 1.0)):
        np.testing.assert_allclose(np.asarray(built_inside(angle, velocity)),
                                   np.asarray(outside.action(jnp.float32(angle), jnp.float32(velocity))), atol=1e-6)


def test_brax_wrappers_accept_the_env(env):
    from compact_jax.envs.wrappers import wrap_for_brax_training

    wrapped = wrap_for_brax_training(env, episode_length=3)
    state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
    first_angle = np.asarray(state.info["angle"])
    step = jax.jit(wrapped.step)
    dones = []
    for _ in range(3):
        state = step(state, jnp.ones((2, 1)))
        dones.append(np.asarray(state.done).tolist())
    # truncation at episode_length, then the auto-reset restores the starting physics state
    assert dones == [[0, 0], [0, 0], [1, 1]]
    assert np.asarray(state.info["truncation"]).tolist() == [1, 1]
    np.testing.assert_allclose(np.asarray(state.data.qpos[:, 0]), first_angle, atol=1e-6)
    assert state.info["episode_metrics"]["sum_reward"].shape == (2,)
