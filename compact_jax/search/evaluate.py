"""One vmapped evaluation of a whole population of pruned TD-MPC controllers (COM-PACT, Sec. "Performance
Evaluation Function").

Each CMA-ES sample ``x`` becomes coefficients ``c`` (``space.SearchSpace``), a pruned controller at the dense shapes
(``compact_jax.pruning.pruned_params``: the layers that read removed units refit by the ``Compensation``, then
the removed units zeroed, so every controller compiles to one program; the refit runs per candidate inside the
vmap) and ``K`` closed-loop episodes from fixed starts, scored by the Lyapunov function on the dense reference
encoder's latents (``compact_jax.lyapunov.closed_loop``). One jitted call evaluates the population. The params
pruned (``base``) are the dense agent's unless given (a pruned and fine-tuned agent, pruned further); V always reads
the dense reference.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp

from compact_jax.envs.pendulum import PendulumSwingup
from compact_jax.lyapunov.closed_loop import population_closed_loop_v
from compact_jax.lyapunov.metrics import StabilityCriteria, aggregate, stability_metrics
from compact_jax.lyapunov.model import LyapunovConfig
from compact_jax.pruning import Compensation, GroupSet, pruned_params, sparsity
from compact_jax.search.space import SearchSpace
from compact_jax.tdmpc.config import TDMPCConfig

# ``evaluate(c)``: the metrics of the controllers pruned with coefficients ``c`` (P, n_groups) — at least
# ``"sparsity"`` (P,) and ``"aggregate"`` ({metric: (P,)}, ``compact_jax.lyapunov.metrics``); see ``make_evaluator``.
Evaluator = Callable[[jax.Array], dict]


@dataclasses.dataclass(frozen=True)
class EvaluationSetup:
    """Everything static of the evaluation: the groups, search space, environment, configs and controller."""

    groups: GroupSet
    space: SearchSpace
    env: PendulumSwingup
    cfg: TDMPCConfig
    lyap_cfg: LyapunovConfig
    controller: str = "policy"
    criteria: StabilityCriteria = StabilityCriteria()
    criterion: str = "both"


def _evaluate_population(population, params, v_variables, keys, setup: EvaluationSetup) -> dict:
    trace = population_closed_loop_v(params, population, v_variables, keys, env=setup.env, cfg=setup.cfg,
                                     lyap_cfg=setup.lyap_cfg, controller=setup.controller)
    metrics = stability_metrics(trace.v, trace.angle, trace.reward, setup.criteria)
    per = metrics["per_episode"]
    # the short check asks what the verdict's gate asks: V's criterion, the pole settled by angle, or both
    settled = per["angle_settled"] & (per["angle_settle_step"] <= trace.angle.shape[-1] - setup.criteria.hold)
    stable = {"lyapunov": per["stable"], "physical": settled, "both": per["stable"] & settled}[setup.criterion]
    per = {**per, "v_stable": per["stable"], "stable": stable}
    return {"aggregate": aggregate(per), "per_episode": per, "v": trace.v, "angle": trace.angle}


def _population(c, base, compensation, groups: GroupSet):
    return jax.vmap(lambda ci: pruned_params(groups, base, ci, compensation))(c)


def _evaluate_coefficients(c, params, v_variables, keys, compensation, base, setup: EvaluationSetup) -> dict:
    s = jax.vmap(lambda ci: sparsity(setup.groups, params, ci))(c)
    population = _population(c, base, compensation, setup.groups)
    return {"c": c, "sparsity": s, **_evaluate_population(population, params, v_variables, keys, setup)}


_evaluate_jit = jax.jit(_evaluate_coefficients, static_argnames="setup")
_evaluate_population_jit = jax.jit(_evaluate_population, static_argnames="setup")
_population_jit = jax.jit(_population, static_argnames="groups")


def population(c, base, compensation: Compensation | None, groups: GroupSet):
    """The controllers pruned from ``base`` with each row of ``c`` ``(P, n_groups)`` and compensated, at the dense
    shapes (a leading axis ``P`` on every leaf)."""
    return _population_jit(jnp.asarray(c, jnp.float32), base, compensation, groups)


def evaluate_population(population, params, v_variables, keys: jax.Array, setup: EvaluationSetup) -> dict:
    """``evaluate_coefficients`` for given controllers: ``population`` is TOLD params at the dense shapes with a
    leading axis ``P`` (e.g. ``pruning.expand`` of fine-tuned compacted models); no ``c`` or ``sparsity``."""
    return _evaluate_population_jit(population, params, v_variables, keys, setup)


def evaluate_coefficients(c: jax.Array, params, v_variables, keys: jax.Array, setup: EvaluationSetup,
                          compensation: Compensation | None = None, base=None) -> dict:
    """Metrics of the controllers pruned with full coefficient vectors ``c`` ``(P, n_groups)``, ``K = len(keys)``
    episodes each: ``{"c", "sparsity" (P,), "aggregate" {name: (P,)}, "per_episode" {name: (P, K)}, "v", "angle"
    (P, K, T+1)}``. ``params``: the dense agent (the reference whose encoder V reads, and what is pruned unless
    ``base`` is given); ``compensation``: the refit of the layers that read removed units (``None``: none)."""
    c = jnp.asarray(c, jnp.float32)
    if c.ndim != 2 or c.shape[1] != len(setup.groups):
        raise ValueError(f"c must have shape (population, {len(setup.groups)}), got {c.shape}")
    return _evaluate_jit(c, params, v_variables, keys, compensation, params if base is None else base, setup)


def make_evaluator(params, v_variables, keys: jax.Array, setup: EvaluationSetup,
                   compensation: Compensation | None = None, base=None) -> Evaluator:
    """``evaluate(c)``: ``evaluate_coefficients`` of the population's coefficients ``c`` ``(P, n_groups)`` on the
    fixed episode ``keys``, the one function the search calls per generation."""

    def evaluate(c: jax.Array) -> dict:
        return evaluate_coefficients(c, params, v_variables, keys, setup, compensation, base)

    return evaluate
