"""A TD-MPC agent's control step as a plain function of arrays: what a robot runs, and what gets exported.

    step = controller_step(cfg, params, "plan")
    inputs = step.initial_inputs(obs, key)               # [obs, mean, first, key_data]
    action, mean, first = step.fn(*inputs)
    inputs = step.next_inputs(inputs, outputs, next_obs, next_key)

The weights are closed over, so ``fn`` takes only what changes from one control step to the next:

- ``policy``: ``fn(obs) -> action`` — ``tanh(π(h(obs)))`` (``planner.policy_action``);
- ``plan``: ``fn(obs, mean, first, key_data) -> (action, next_mean, next_first)`` — one MPPI step
  (``planner.plan``); the ``PlannerState`` travels as its two arrays and the PRNG key as its ``uint32[2]`` key data, because exported
  formats know no dataclasses or typed keys.

``obs`` is one ``(28, 28, 9)`` uint8 observation (no batch axis), ``action`` ``(action_dim,)`` float32.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import jax
import numpy as np

from compact_jax.tdmpc.config import TDMPCConfig
from compact_jax.tdmpc.planner import PlannerState, init_planner_state, plan, policy_action

@dataclasses.dataclass(frozen=True)
class ControllerKind:
    """One way a TD-MPC agent acts — registered once by name (as brax registers an ``Env``), so every layer asks
    the kind instead of comparing names: ``components``, the TOLD components it reads (the groups a search may
    prune; pruning the others changes nothing it does); ``plans``, whether it runs MPPI (a planner config applies,
    and a ``PlannerState`` and a PRNG key travel from step to step); ``make_act(params, cfg, *, horizon, min_std,
    explore) -> (act, initial carry)``, its ``envs.rollout`` controller; ``make_fn(cfg, params)``, its exported
    control step over ``input_names`` → ``output_names``; ``latency_reps``, repetitions of a latency measurement
    (a plan costs ≈ 10³ policy steps); ``round_groups``, shell patterns of the layer groups a search rounds to
    hardware-friendly widths by default — the layers its time goes to: the encoder's convolutions (XLA:CPU runs
    them much slower at odd channel counts), and under the planner every MLP it rolls out (the products are
    about two thirds of a plan, ``benchmarks.plan_breakdown``)."""

    name: str
    components: tuple[str, ...]
    plans: bool
    make_act: Callable
    make_fn: Callable
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    latency_reps: int
    round_groups: tuple[str, ...]
    summary: str


_KINDS: dict[str, ControllerKind] = {}


def register_controller(kind: ControllerKind) -> ControllerKind:
    if kind.name in _KINDS:
        raise ValueError(f"controller {kind.name!r} is registered already")
    _KINDS[kind.name] = kind
    return kind


def controller_kind(name: str) -> ControllerKind:
    """The registered kind ``name``; ``ValueError`` naming the choices otherwise."""
    try:
        return _KINDS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown controller {name!r}; choose one of {tuple(_KINDS)}") from None


def plan_act(params, cfg: TDMPCConfig, *, horizon: int | None = None, min_std=None, explore=False):
    """MPPI (``planner.plan``); the carry is the ``PlannerState`` (start from ``init_planner_state(cfg)``)."""

    def act(carry, state, key):
        return plan(params, state.obs, carry, key, cfg, horizon=horizon, min_std=min_std, explore=explore)

    return act


def policy_act(params, cfg: TDMPCConfig):
    """The policy network alone, ``tanh(π(h(obs)))``."""

    def act(carry, state, key):
        return policy_action(params, state.obs, cfg), carry

    return act


def _policy_fn(cfg: TDMPCConfig, params):
    def fn(obs):
        return policy_action(params, obs, cfg)

    return fn


def _plan_fn(cfg: TDMPCConfig, params):
    def fn(obs, mean, first, key_data):
        action, state = plan(params, obs, PlannerState(mean=mean, first=first), jax.random.wrap_key_data(key_data), cfg)
        return action, state.mean, state.first

    return fn


register_controller(ControllerKind(
    name="policy", components=("encoder", "pi"), plans=False,
    make_act=lambda params, cfg, **_: (policy_act(params, cfg), ()), make_fn=_policy_fn,
    input_names=("obs",), output_names=("action",), latency_reps=200, round_groups=("encoder/Conv_*",),
    summary="the policy network alone, tanh(mu_pi(h(obs)))"))
register_controller(ControllerKind(
    name="plan", components=("encoder", "dynamics", "reward", "pi", "q1", "q2"), plans=True,
    make_act=lambda params, cfg, *, horizon=None, min_std=None, explore=False: (
        plan_act(params, cfg, horizon=horizon, min_std=min_std, explore=explore), init_planner_state(cfg)),
    make_fn=_plan_fn, input_names=("obs", "mean", "first", "key"), output_names=("action", "next_mean", "next_first"),
    latency_reps=10, round_groups=("encoder/Conv_*", "dynamics/*", "reward/*", "pi/*", "q1/*", "q2/*"),
    summary="the MPPI planner (Hansen et al. 2022, Alg. 1)"))

# The one list of controller names every layer and CLI uses ("controller", never "mode").
CONTROLLERS = tuple(_KINDS)


@dataclasses.dataclass(frozen=True)
class ControllerStep:
    """One control step ``fn`` of a controller kind, with the names and example values of its inputs/outputs."""

    controller: str
    fn: Callable
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    cfg: TDMPCConfig

    @property
    def plans(self) -> bool:
        return controller_kind(self.controller).plans

    def initial_inputs(self, obs: np.ndarray, key_data: np.ndarray | None = None) -> list[np.ndarray]:
        """The inputs of the first step of an episode (planner: zero mean, ``first`` set)."""
        obs = np.asarray(obs, np.uint8)
        if not self.plans:
            return [obs]
        state = init_planner_state(self.cfg)
        key_data = np.zeros(2, np.uint32) if key_data is None else np.asarray(key_data, np.uint32)
        return [obs, np.asarray(state.mean), np.asarray(state.first), key_data]

    def next_inputs(self, inputs: Sequence[np.ndarray], outputs: Sequence[np.ndarray], obs: np.ndarray,
                    key_data: np.ndarray | None = None) -> list[np.ndarray]:
        """The next step's inputs: the new observation, the planner state the last step returned, a new key."""
        if not self.plans:
            return [np.asarray(obs, np.uint8)]
        key_data = inputs[3] if key_data is None else np.asarray(key_data, np.uint32)
        return [np.asarray(obs, np.uint8), np.asarray(outputs[1]), np.asarray(outputs[2]), key_data]


def controller_step(cfg: TDMPCConfig, params, controller: str) -> ControllerStep:
    """The control step of ``controller`` (a registered kind) for the agent ``(cfg, params)``."""
    kind = controller_kind(controller)
    return ControllerStep(kind.name, kind.make_fn(cfg, params), kind.input_names, kind.output_names, cfg)


def key_sequence(seed: int, n: int) -> list[np.ndarray]:
    """``n`` planner keys as ``uint32[2]`` key data (``split(key(seed), n)``), computed once up front."""
    return list(np.asarray(jax.random.key_data(jax.random.split(jax.random.key(seed), n))))
