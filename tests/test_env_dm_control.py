"""Our MJX pendulum against dm_control's own ``suite.load("pendulum", "swingup")`` (the paper's task).

Same model parameters; and from the same start, under the same random torques held for 8 physics steps (TD-MPC's
action repeat), our env's angle and angular velocity after every agent step follow dm_control's (float64 MuJoCo) to
1e-4 and the rewards are equal. Then the dm_control backend (``envs.dmc``, ``experiments.evaluate --backend
dm_control``) that runs our controllers in dm_control itself. dm_control is a test-only dependency (``[test]``).
"""

import os

os.environ.setdefault("MUJOCO_GL", "disable")  # no OpenGL here: dm_control must not try to open a window

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from dm_control import suite

from compact_jax.envs import PendulumSwingup
from compact_jax.envs.dmc import DmControlSwingup
from experiments import evaluate

ACTION_REPEAT = 8
TOLERANCE = 1e-4


@pytest.fixture(scope="module")
def env():
    return PendulumSwingup()  # the default dynamics must be dm_control's


def test_model_parameters_are_dm_controls(env):
    theirs = suite.load("pendulum", "swingup").physics.model.ptr  # the mujoco.MjModel itself
    ours = env.mj_model
    assert ours.opt.integrator == theirs.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert ours.opt.timestep == theirs.opt.timestep
    np.testing.assert_allclose(ours.opt.gravity, theirs.opt.gravity)
    pole_ours = mujoco.mj_name2id(ours, mujoco.mjtObj.mjOBJ_BODY, "pole")
    pole_theirs = mujoco.mj_name2id(theirs, mujoco.mjtObj.mjOBJ_BODY, "pole")
    for field in ("body_mass", "body_inertia", "body_ipos"):
        np.testing.assert_allclose(getattr(ours, field)[pole_ours], getattr(theirs, field)[pole_theirs],
                                   err_msg=field)
    for field in ("dof_damping", "dof_armature", "dof_frictionloss", "jnt_axis", "actuator_gear",
                  "actuator_ctrlrange", "actuator_ctrllimited"):
        np.testing.assert_array_equal(getattr(ours, field), getattr(theirs, field), err_msg=field)
    assert ours.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP == 0  # damping implicit in both


def _dm_control_episode(seed: int, start: float | None, torques: np.ndarray):
    """dm_control from its own start draw (or ``start``), rounded to float32 so both envs start identically, under
    ``torques`` each held for ACTION_REPEAT physics steps: start, per agent step (angle, velocity, reward), and the
    angles after every physics step."""
    dmc = suite.load("pendulum", "swingup", task_kwargs={"random": seed})
    timestep = dmc.reset()
    physics = dmc.physics
    assert physics.data.qvel[0] == 0.0 and -np.pi <= physics.data.qpos[0] < np.pi
    start = np.float32(physics.data.qpos[0] if start is None else start)
    with physics.reset_context():
        physics.data.qpos[0] = start
    per_step, physics_angles = [], []
    for k, torque in enumerate(torques):
        reward = 0.0
        for _ in range(ACTION_REPEAT):
            assert not timestep.last()
            timestep = dmc.step(np.array([torque]))
            reward += timestep.reward
            physics_angles.append(physics.data.qpos[0])
        per_step.append((physics.data.qpos[0], physics.data.qvel[0], reward))
    assert timestep.last(), "dm_control's episode is 1000 physics steps = 125 agent steps at action repeat 8"
    return start, np.asarray(per_step), np.asarray(physics_angles)


def test_env_follows_dm_control_under_random_torques(env):
    episodes = [(0, None), (1, None), (2, None), (3, None), (4, np.radians(3.0)), (5, np.radians(-6.5))]
    torques = np.random.default_rng(0).uniform(-1.0, 1.0, (len(episodes), env.episode_length)).astype(np.float32)
    starts, theirs, physics_angles = zip(*(_dm_control_episode(seed, start, u)
                                           for (seed, start), u in zip(episodes, torques)))
    theirs = np.stack(theirs)

    def ours(start, actions):
        def body(state, action):
            state = env.step(state, action[None])
            return state, (state.info["angle"], state.info["angular_velocity"], state.reward)

        return jax.lax.scan(body, env.reset_to(start, jnp.zeros(())), actions)[1]

    angle, velocity, reward = (np.asarray(x) for x in
                               jax.jit(jax.vmap(ours))(jnp.asarray(np.array(starts)), jnp.asarray(torques)))
    angle_error = np.abs(np.angle(np.exp(1j * (angle - theirs[..., 0]))))
    assert angle_error.max() <= TOLERANCE, angle_error.max(axis=1)
    np.testing.assert_allclose(velocity, theirs[..., 1], rtol=0, atol=TOLERANCE)
    # Rewards: equal, and the comparison means something: some steps earn reward, and dm_control's trajectory never
    # passes closer to the ±8° boundary than our error, so equality is not luck of rounding.
    np.testing.assert_array_equal(reward, theirs[..., 2])
    assert reward.sum() > 0
    margin = np.abs(np.abs(np.angle(np.exp(1j * np.concatenate(physics_angles)))) - np.radians(8.0)).min()
    assert margin > 2 * angle_error.max(), (margin, angle_error.max())


def test_dm_control_backend_sees_what_our_env_shows(env):
    """envs.dmc: dm_control's physics behind our env's interface, pixels from our renderer on dm_control's state."""
    backend = DmControlSwingup(env)
    torques = np.random.default_rng(1).uniform(-1.0, 1.0, 12).astype(np.float32)
    ours, theirs = jax.jit(env.reset_to)(jnp.float32(0.1), jnp.zeros(())), backend.reset_to(np.float32(0.1))
    step = jax.jit(env.step)
    rewards = []
    for u in torques:
        ours, theirs = step(ours, jnp.array([u])), backend.step(theirs, np.array([u]))
        assert theirs.obs.shape == ours.obs.shape and theirs.obs.dtype == ours.obs.dtype
        # the states agree to ~1e-6, so at most a pixel on a geom's edge may differ
        assert np.mean(np.asarray(theirs.obs) != np.asarray(ours.obs)) < 0.01
        assert float(theirs.reward) == float(ours.reward)
        assert abs(float(theirs.info["angle"]) - float(ours.info["angle"])) < TOLERANCE
        rewards.append(float(theirs.reward))
    assert int(theirs.info["step"]) == len(torques) and sum(rewards) > 0  # it started in the upright zone
    with pytest.raises(ValueError, match="one finite action"):
        backend.step(theirs, np.array([np.nan]))


def test_evaluate_runs_a_controller_in_dm_control(tmp_path):
    result = evaluate.main(["--controller", "scripted", "--backend", "dm_control", "--episodes", "2", "--seed", "3",
                            "--out", str(tmp_path / "dmc"), "--no-progress"])
    assert (result["backend"], result["integrator"], result["agent_integrator"]) == ("dm_control", "euler", None)
    assert len(result["returns"]) == 2 and result["return_mean"] > 600  # it swings up in dm_control itself
    for flags, message in ((["--gif"], "--gif"), (["--integrator", "rk4"], "integrates with euler")):
        with pytest.raises(SystemExit, match=message):
            evaluate.main(["--controller", "scripted", "--backend", "dm_control", "--out", str(tmp_path / "bad"),
                           *flags])
        assert not (tmp_path / "bad").exists()
