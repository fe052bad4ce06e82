"""The evaluation contract of the coefficient search: Lyapunov traces of closed-loop episodes (COM-PACT,
Sec. "Performance Evaluation Function").

A controller (dense or pruned TOLD params) swings the MJX pendulum up from pixels; every observation is *also*
encoded by the dense **reference** encoder and scored by the Lyapunov function V trained on that encoder's latents,
so every controller, pruned or not, is judged in the same coordinates. Only V, the hinge angle and the reward come
back per step (a ``lax.scan`` carries the pixels), so a population of controllers × episodes × steps stays small.

Controllers (``make_controller``, ``compact_jax.tdmpc.controller.CONTROLLERS``):

- ``"policy"``: TD-MPC's policy alone, ``a = tanh(μ_π(h(obs)))`` — cheap; what the population search uses;
- ``"plan"``: the full MPPI planner (``compact_jax.tdmpc.planner.plan``), warm-started within each episode —
  Hansen et al. 2022's agent, ≈ 400× the compute per step.

``closed_loop_v`` runs ``K`` episodes (one per key) of one controller; ``population_closed_loop_v`` vmaps it over a
leading population axis of the controller's params. Both are jitted; the environment, configs and controller are static.
With the policy controller ``policy_fn(ctrl_params, obs) -> action`` may replace TD-MPC's policy (default
``tdmpc.planner.policy_action``), e.g. a masked policy whose ``ctrl_params`` are shared dense weights plus per-unit
masks; pass a module-level function (it is a static argument: a new function object recompiles).

``ActionPerturbation`` changes what the controller's action does to the pendulum — Gaussian noise, a sign flip or
zero torque from a given step on — to test the stability verdict on loops that are known to be destabilised
(``experiments.lyapunov_validate``). Its fields are arrays, so perturbed controllers are one more population axis,
not another compilation.
"""

from __future__ import annotations

from functools import partial
import dataclasses
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from compact_jax.envs.pendulum import PendulumSwingup, State
from compact_jax.envs.rollout import Controller, episode
from compact_jax.lyapunov.model import LyapunovConfig, lyapunov_value
from compact_jax.tdmpc.config import ModelConfig, TDMPCConfig
from compact_jax.tdmpc.model import TOLD
from compact_jax.tdmpc.controller import controller_kind



@struct.dataclass
class ClosedLoopTrace:
    """Per-episode traces: ``v``, ``angle`` (rad, 0 = upright) and ``velocity`` (rad/s) at steps 0 … T, shape
    ``(..., K, T+1)`` (step 0 is the initial state), and ``reward`` of each step, ``(..., K, T)``."""

    v: jax.Array
    angle: jax.Array
    velocity: jax.Array
    reward: jax.Array


NEVER = 2**30  # a step no episode reaches: the perturbation never starts


@struct.dataclass
class ActionPerturbation:
    """What happens to the controller's action ``a`` at agent step ``t`` (0-based) before the env clips it:
    negated from ``flip_from`` on, plus Gaussian noise of std ``noise_std`` (clipped to [-1, 1]), and replaced by
    zero torque from ``drop_from`` on and before ``zero_until`` (a late start), and — a **basin** of ``basin`` rad —
    whenever the pole, once it came within ``basin`` of upright, has left it (until it falls past 90°, when the
    swing-up may catch it again): a controller that catches only within ``basin``. Two mismatches of the loop
    itself (``experiments.robustness``): the controller's action reaches the motor ``delay`` agent steps late (0 or
    1), and it sees the frames with Gaussian pixel noise of std ``pixel_noise`` (0–255 units; V still reads the
    clean frames). ``none()`` changes nothing; leaves may carry a leading population axis."""

    noise_std: jax.Array
    drop_from: jax.Array
    flip_from: jax.Array
    zero_until: jax.Array
    basin: jax.Array
    delay: jax.Array
    pixel_noise: jax.Array

    @classmethod
    def none(cls) -> "ActionPerturbation":
        return cls(jnp.zeros((), jnp.float32), jnp.asarray(NEVER, jnp.int32), jnp.asarray(NEVER, jnp.int32),
                   jnp.zeros((), jnp.int32), jnp.asarray(jnp.inf, jnp.float32), jnp.zeros((), jnp.int32),
                   jnp.zeros((), jnp.float32))

    @classmethod
    def noise(cls, std: float) -> "ActionPerturbation":
        return cls.none().replace(noise_std=jnp.asarray(std, jnp.float32))

    @classmethod
    def drop(cls, step: int) -> "ActionPerturbation":
        return cls.none().replace(drop_from=jnp.asarray(step, jnp.int32))

    @classmethod
    def flip(cls, step: int) -> "ActionPerturbation":
        return cls.none().replace(flip_from=jnp.asarray(step, jnp.int32))

    @classmethod
    def late(cls, step: int) -> "ActionPerturbation":
        return cls.none().replace(zero_until=jnp.asarray(step, jnp.int32))

    @classmethod
    def within(cls, basin_deg: float) -> "ActionPerturbation":
        return cls.none().replace(basin=jnp.asarray(math.radians(basin_deg), jnp.float32))

    @classmethod
    def delayed(cls, steps: int = 1) -> "ActionPerturbation":
        if steps not in (0, 1):
            raise ValueError(f"an action delay of 0 or 1 agent steps, got {steps}")
        return cls.none().replace(delay=jnp.asarray(steps, jnp.int32))

    @classmethod
    def noisy_pixels(cls, std: float) -> "ActionPerturbation":
        return cls.none().replace(pixel_noise=jnp.asarray(std, jnp.float32))

    def observe(self, obs: jax.Array, key: jax.Array) -> jax.Array:
        """What the controller sees: the frames with the pixel noise, rounded and clipped to uint8's range."""
        noisy = jnp.clip(jnp.round(obs.astype(jnp.float32) + self.pixel_noise * jax.random.normal(key, obs.shape)),
                         0, 255).astype(obs.dtype)
        return jnp.where(self.pixel_noise > 0, noisy, obs)

    def latch(self, latched: jax.Array, angle: jax.Array) -> jax.Array:
        """The basin's latch after a step at ``angle``: set inside the basin, cleared past 90° (fallen)."""
        return (latched | (jnp.abs(angle) <= self.basin)) & (jnp.abs(angle) <= 0.5 * jnp.pi)

    def __call__(self, action: jax.Array, step: jax.Array, key: jax.Array, angle: jax.Array = 0.0,
                 latched: jax.Array = False) -> jax.Array:
        action = jnp.where(step >= self.flip_from, -action, action)
        noisy = jnp.clip(action + self.noise_std * jax.random.normal(key, action.shape), -1.0, 1.0)
        action = jnp.where(self.noise_std > 0, noisy, action)
        outside = latched & (jnp.abs(angle) > self.basin)
        return jnp.where((step >= self.drop_from) | (step < self.zero_until) | outside, jnp.zeros_like(action),
                         action)


def encode(model_cfg: ModelConfig, params, obs: jax.Array) -> jax.Array:
    """The TOLD encoder ``z = h(obs)`` for any leading batch shape."""
    return TOLD(model_cfg).apply(params, obs, method=TOLD.encode)


PolicyFn = Callable[[Any, jax.Array], jax.Array]


def make_controller(ctrl_params, cfg: TDMPCConfig, controller: str, policy_fn: PolicyFn | None = None,
                    perturbation: ActionPerturbation | None = None) -> tuple[Controller, Any]:
    """``(act, initial carry)`` of the TD-MPC ``controller`` (``"policy"`` or ``"plan"``) for one environment, in
    ``compact_jax.envs.rollout``'s ``act(carry, state, key) -> (action, carry)`` form.

    ``policy_fn(ctrl_params, obs) -> action`` replaces the policy of the ``"policy"`` controller (default: TD-MPC's
    ``tanh(μ_π(h(obs)))``); ``perturbation`` is applied to every action (default: none).
    """
    act, carry = _make_controller(ctrl_params, cfg, controller, policy_fn)
    if perturbation is None:
        return act, carry

    def act_perturbed(c, state, key):
        c, latched, previous = c
        k_act, k_perturb, k_pixels = jax.random.split(key, 3)
        action, c = act(c, state.replace(obs=perturbation.observe(state.obs, k_pixels)), k_act)
        angle = state.info["angle"]
        latched = perturbation.latch(latched, angle)
        action = perturbation(action, state.info["step"], k_perturb, angle, latched)
        return jnp.where(perturbation.delay > 0, previous, action), (c, latched, action)

    return act_perturbed, (carry, jnp.zeros((), bool), jnp.zeros((1,), jnp.float32))


def _make_controller(ctrl_params, cfg: TDMPCConfig, controller: str, policy_fn: PolicyFn | None):
    kind = controller_kind(controller)
    if policy_fn is None:
        return kind.make_act(ctrl_params, cfg)
    if kind.plans:
        raise ValueError(f"policy_fn replaces the policy network of the 'policy' controller only, not {controller!r}")

    def act_policy(carry, state, key):
        del key
        return policy_fn(ctrl_params, state.obs), carry

    return act_policy, ()


def trace_episode(
    env: PendulumSwingup,
    act: Controller,
    carry: Any,
    initial_state: State,
    key: jax.Array,
    features: Callable[[State], Any],
    length: int | None = None,
) -> tuple[Any, jax.Array]:
    """One episode from ``initial_state``: ``(features of the states 0 … T stacked on axis 0, rewards (T,))``.

    ``features(state)`` picks what to keep per step (e.g. the reference latent, or V of it, and the angle).
    """

    def observe(state, action):
        del action
        return {"features": features(state), "reward": state.reward}

    _, trace = episode(env, act, carry, key, initial_state=initial_state, observe=observe, length=length)
    stacked = jax.tree.map(lambda first, rest: jnp.concatenate([first[None], rest]), features(initial_state),
                           trace["features"])
    return stacked, trace["reward"]


def v_features(ref_params, v_variables, cfg: TDMPCConfig, lyap_cfg: LyapunovConfig):
    def features(state):
        z = encode(cfg.model, ref_params, state.obs)
        return {"v": lyapunov_value(lyap_cfg, v_variables, z), "angle": state.info["angle"],
                "velocity": state.info["angular_velocity"]}

    return features


def _closed_loop_v(ref_params, ctrl_params, v_variables, keys, perturbation, *, env, cfg, lyap_cfg, controller,
                   length, policy_fn):
    act, carry = make_controller(ctrl_params, cfg, controller, policy_fn, perturbation)
    features = v_features(ref_params, v_variables, cfg, lyap_cfg)

    def one(key):
        k_reset, k_act = jax.random.split(key)
        stacked, reward = trace_episode(env, act, carry, env.reset(k_reset), k_act, features, length)
        return ClosedLoopTrace(v=stacked["v"], angle=stacked["angle"], velocity=stacked["velocity"], reward=reward)

    return jax.vmap(one)(keys)


_STATIC = ("env", "cfg", "lyap_cfg", "controller", "length", "policy_fn")


@partial(jax.jit, static_argnames=_STATIC)
def closed_loop_v(
    ref_params,
    ctrl_params,
    v_variables,
    keys: jax.Array,
    *,
    env: PendulumSwingup,
    cfg: TDMPCConfig,
    lyap_cfg: LyapunovConfig,
    controller: str = "policy",
    length: int | None = None,
    policy_fn: PolicyFn | None = None,
    perturbation: ActionPerturbation | None = None,
) -> ClosedLoopTrace:
    """``K = len(keys)`` closed-loop episodes of the controller ``ctrl_params``, scored through the dense reference.

    Args:
      ref_params: the dense reference agent's TOLD variables (only its encoder is used).
      ctrl_params: the controller's TOLD variables (same architecture; pruned units zeroed).
      v_variables: the Lyapunov function's variables (``LyapunovNet(lyap_cfg)``).
      keys: ``(K,)`` PRNG keys; episode ``k`` starts at ``env.reset(split(keys[k])[0])``, so fixed keys give every
        controller the same starts.
      env, cfg, lyap_cfg: the environment and configs (static).
      controller: ``"policy"`` or ``"plan"`` (static, see the module docstring).
      length: steps per episode (static; default ``env.episode_length`` = 125).
      policy_fn: ``(ctrl_params, obs) -> action`` replacing TD-MPC's policy in the ``"policy"`` controller (static).
      perturbation: an ``ActionPerturbation`` applied to every action (default none).

    Returns:
      ``ClosedLoopTrace`` with ``v``, ``angle``, ``velocity`` of shape ``(K, T+1)`` and ``reward`` ``(K, T)``.
    """
    return _closed_loop_v(ref_params, ctrl_params, v_variables, keys, perturbation, env=env, cfg=cfg,
                          lyap_cfg=lyap_cfg, controller=controller, length=length, policy_fn=policy_fn)


@partial(jax.jit, static_argnames=_STATIC)
def population_closed_loop_v(
    ref_params,
    population_params,
    v_variables,
    keys: jax.Array,
    *,
    env: PendulumSwingup,
    cfg: TDMPCConfig,
    lyap_cfg: LyapunovConfig,
    controller: str = "policy",
    length: int | None = None,
    policy_fn: PolicyFn | None = None,
    perturbation: ActionPerturbation | None = None,
) -> ClosedLoopTrace:
    """``closed_loop_v`` for ``P`` controllers at once: ``population_params`` has a leading axis ``P`` on every
    leaf, and so has ``perturbation`` if given (one per controller); every controller runs the same ``K`` starts.
    Returns traces of shape ``(P, K, T+1)`` / ``(P, K, T)``."""
    run = partial(_closed_loop_v, env=env, cfg=cfg, lyap_cfg=lyap_cfg, controller=controller, length=length,
                  policy_fn=policy_fn)
    return jax.vmap(run, in_axes=(None, 0, None, None, 0))(ref_params, population_params, v_variables, keys,
                                                          perturbation)


# -- verdict episodes: a trunk (task + hold) and branches from its last state (``compact_jax.lyapunov.verdict``) ----
@struct.dataclass
class VerdictTrace:
    """Traces of verdict (or margin) episodes. The **trunk** (the task and the hold): ``v``, ``angle``, ``velocity``
    at steps 0 … Lt, ``(..., K, Lt+1)``, ``reward`` and ``invalid`` (the env refused a non-finite action) of each
    step, ``(..., K, Lt)``. The **branches**, each continued from the trunk's last state after a push of its own:
    ``branch_v``, ``branch_angle``, ``branch_velocity`` ``(..., K, B, Lb+1)`` (index 0: the trunk's last state, before
    the push), ``branch_reward``, ``branch_invalid`` ``(..., K, B, Lb)``."""

    v: jax.Array
    angle: jax.Array
    velocity: jax.Array
    reward: jax.Array
    invalid: jax.Array
    branch_v: jax.Array
    branch_angle: jax.Array
    branch_velocity: jax.Array
    branch_reward: jax.Array
    branch_invalid: jax.Array


TRACE_FIELDS = tuple(f.name for f in dataclasses.fields(VerdictTrace))


def push(state: State, kick: jax.Array) -> State:
    """The angular velocity jumps by ``kick`` rad/s (a push); the frames show it from the next step on."""
    qvel = state.data.qvel + jnp.asarray(kick, state.data.qvel.dtype)
    return state.replace(data=state.data.replace(qvel=qvel), info={**state.info, "angular_velocity": qvel[0]})


def branched_episode(env: PendulumSwingup, act: Controller, carry: Any, features: Callable[[State], Any],
                     start: jax.Array, kicks: jax.Array, key: jax.Array, trunk_length: int, branch_length: int
                     ) -> dict[str, jax.Array]:
    """One verdict episode from ``env.reset_to(*start)``: ``trunk_length`` steps, then, from the trunk's last state
    and controller carry, one branch of ``branch_length`` steps per entry of ``kicks`` ``(B,)``, each pushed by its
    kick before the controller acts (the pushes are *in place*: every branch starts from the same held state, so a
    loop is tested against several pushes for the cost of one swing-up). The trunk's keys are ``split(k_trunk,
    trunk_length)``, every branch's the same ``split(k_branches, branch_length)`` with ``k_trunk, k_branches =
    split(key)`` (common random numbers: two branches differ only by their pushes, so a branch pushed by 0 is the
    loop's own unpushed continuation). Returns ``VerdictTrace``'s fields (one episode). Pure: jit/vmap at the
    edge."""
    state = env.reset_to(start[0], start[1])
    k_trunk, k_branches = jax.random.split(key)

    def body(c, k):
        s, ctrl = c
        action, ctrl = act(ctrl, s, k)
        s = env.step(s, action)
        return (s, ctrl), {"features": features(s), "reward": s.reward, "invalid": s.info["invalid_action"] > 0}

    (held, ctrl), trunk = jax.lax.scan(body, (state, carry), jax.random.split(k_trunk, trunk_length))
    first = features(state)
    last = jax.tree.map(lambda x: x[-1], trunk["features"])

    branch_keys = jax.random.split(k_branches, branch_length)

    def branch(kick):
        _, tr = jax.lax.scan(body, (push(held, kick), ctrl), branch_keys)
        return tr

    branches = jax.vmap(branch)(kicks)
    trunk_f = jax.tree.map(lambda a, rest: jnp.concatenate([a[None], rest]), first, trunk["features"])
    branch_f = jax.tree.map(lambda a, rest: jnp.concatenate([jnp.broadcast_to(a, (kicks.shape[0],) + a.shape)[:, None],
                                                             rest], axis=1), last, branches["features"])
    return {"v": trunk_f["v"], "angle": trunk_f["angle"], "velocity": trunk_f["velocity"], "reward": trunk["reward"],
            "invalid": trunk["invalid"], "branch_v": branch_f["v"], "branch_angle": branch_f["angle"],
            "branch_velocity": branch_f["velocity"], "branch_reward": branches["reward"],
            "branch_invalid": branches["invalid"]}


def verdict_starts(keys: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Per episode key: the start ``(angle, velocity)`` — the task's, as ``env.reset`` draws it from the first half
    of ``split(key)`` — a random sign (for the large kick) and the controller's key."""

    def one(key):
        k_reset, k_act = jax.random.split(key)
        angle = jax.random.uniform(k_reset, (), minval=-jnp.pi, maxval=jnp.pi)
        k_act, k_sign = jax.random.split(k_act)
        sign = jnp.where(jax.random.bernoulli(k_sign), 1.0, -1.0)
        return jnp.stack([angle, jnp.zeros(())]), sign, k_act

    return jax.vmap(one)(keys)


def _tdmpc_branched(ref_params, ctrl_params, v_variables, starts, kicks, keys, perturbation, *, env, cfg, lyap_cfg,
                    controller, trunk_length, branch_length, policy_fn):
    act, carry = make_controller(ctrl_params, cfg, controller, policy_fn, perturbation)
    features = v_features(ref_params, v_variables, cfg, lyap_cfg)

    def one(start, kick, key):
        return VerdictTrace(**branched_episode(env, act, carry, features, start, kick, key, trunk_length,
                                               branch_length))

    return jax.vmap(one)(starts, kicks, keys)


_BRANCHED = ("env", "cfg", "lyap_cfg", "controller", "trunk_length", "branch_length", "policy_fn")


@partial(jax.jit, static_argnames=_BRANCHED)
def population_verdict_v(ref_params, population_params, v_variables, starts, kicks, keys, *,
                         env: PendulumSwingup, cfg: TDMPCConfig, lyap_cfg: LyapunovConfig, controller: str = "policy",
                         trunk_length: int, branch_length: int, policy_fn: PolicyFn | None = None,
                         perturbation: ActionPerturbation | None = None) -> VerdictTrace:
    """Verdict episodes (``branched_episode``) of ``P`` TD-MPC controllers (a leading axis on every leaf of
    ``population_params``, and of ``perturbation`` if given), each on the same ``K`` episodes: ``starts`` ``(K, 2)``,
    ``kicks`` ``(K, B)`` (every episode's branch pushes), ``keys`` ``(K,)``; scored by V on the dense reference
    encoder. Traces ``(P, K, ...)``."""
    run = partial(_tdmpc_branched, env=env, cfg=cfg, lyap_cfg=lyap_cfg, controller=controller,
                  trunk_length=trunk_length, branch_length=branch_length, policy_fn=policy_fn)
    return jax.vmap(run, in_axes=(None, 0, None, None, None, None, 0))(
        ref_params, population_params, v_variables, starts, kicks, keys, perturbation)
