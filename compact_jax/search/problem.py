"""The pruning problem of a TD-MPC agent: where pruning (generic) meets the agent, its V and the pendulum.

``load_problem`` reads the dense agent and its Lyapunov function, traces TD-MPC's closed loop for the groups
(``closed_loop.told_closed_loop_fn``), ranks every group's units by importance on the dense weights and picks the
groups the search sets: the component-specific ones (the paper leaves coupling groups at c = 0). The ``policy``
controller is ``tanh(μ_π(h(obs)))``, which reads only the encoder and pi, so only their groups are searched —
pruning dynamics, reward or Q would change nothing it does; the ``plan`` controller (the MPPI planner) reads every
component, and all component groups are searched.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import math
import os
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from compact_jax.streams import episode_keys
from compact_jax.envs.pendulum import PendulumSwingup
from compact_jax.lyapunov.io import load_criteria, load_lyapunov, load_physical_criteria, lyapunov_path
from compact_jax.lyapunov.metrics import StabilityCriteria
from compact_jax.lyapunov.model import LyapunovConfig
from compact_jax.lyapunov.verdict import PhysicalCriteria
from compact_jax.pruning import (COMPONENT, Calibration, Compensation, GroupSet, coefficients_for_sparsity,
                                 compacted_shapes, compensate,
                                 find_groups, prepare, rank)
from compact_jax.pruning.compensation import DEFAULT_RIDGE
from compact_jax.pruning.importance import DATA_METHODS
from compact_jax.search.cache import TraceCache
from compact_jax.search.calibration import CALIBRATION_STREAM, calibrate_agent
from compact_jax.search.closed_loop import told_closed_loop_fn, told_example_inputs
from compact_jax.search.evaluate import EvaluationSetup, evaluate_coefficients, population
from compact_jax.search.space import SearchSpace
from compact_jax.tdmpc.checkpoint import agent_env, default_checkpoint_path, load_agent
from compact_jax.tdmpc.config import PlannerConfig, TDMPCConfig
from compact_jax.tdmpc.model import TOLD
from compact_jax.tdmpc.controller import CONTROLLERS, controller_kind



@dataclasses.dataclass(frozen=True)
class Problem:
    """The dense agent, its V and the evaluation setup (groups, search space, env, configs, controller), with how a
    candidate is pruned: the ``compensation`` of the layers that read removed units (``None``: none) and the
    ``base`` params pruned (``None``: the dense ``params``; a pruned, fine-tuned agent at the dense shapes to prune
    it further). ``calibration``: the moments the compensation and the importance were computed from (``None`` if
    neither needed data); ``pruning_info``: how (importance, compensation, calibration episodes, timings);
    ``trace_cache``: where the verdict batches after the search are kept (``search.cache``; ``None``: nowhere);
    ``physical``: the verdict's physical thresholds calibrated with V (``verdict.PhysicalCriteria``)."""

    cfg: TDMPCConfig
    params: Any
    lyap_cfg: LyapunovConfig
    v_variables: Any
    setup: EvaluationSetup
    checkpoint: str
    compensation: Compensation | None = None
    base: Any = None
    calibration: Calibration | None = None
    pruning_info: dict | None = None
    trace_cache: TraceCache | None = None
    physical: PhysicalCriteria = PhysicalCriteria()

    @property
    def groups(self) -> GroupSet:
        return self.setup.groups

    @property
    def space(self) -> SearchSpace:
        return self.setup.space

    @property
    def base_params(self):
        return self.params if self.base is None else self.base

    def pruned(self, cs):
        """The controllers pruned with each row of ``cs`` (compensated, at the dense shapes; leading axis P)."""
        return population(np.asarray(cs, np.float32), self.base_params, self.compensation, self.groups)

    def batch_key(self, kind: str, population, *inputs) -> tuple:
        """What a batch of verdict episodes of ``population`` (params with a leading axis, dense row included)
        depends on, for ``trace_cache``: the controllers themselves, V, the controller kind and its planner, the
        criteria, the env and ``inputs`` (keys, settings)."""
        s = self.setup
        return (kind, population, self.v_variables, s.controller, s.cfg, s.lyap_cfg, s.criteria.to_dict(),
                repr(s.env.config), s.env.episode_length, *inputs)

    def compensated(self, c):
        """The base params with the consumers of what ``c`` removes refit, unmasked (what ``compact`` slices)."""
        return compensate(self.groups, self.base_params, np.asarray(c, np.float32), self.compensation)


@dataclasses.dataclass(frozen=True)
class Layout:
    """A problem's groups (unranked) and search space, known before any calibration: what a check of the input
    needs (``load_problem``'s ``check``). The ranked ``Problem`` has the same group names, sizes and space, so a
    function of ``problem.groups`` and ``problem.space`` alone takes either."""

    groups: GroupSet
    space: SearchSpace


def searched_groups(groups: GroupSet, controller: str) -> list[str]:
    """Names of the component-specific groups whose components ``controller`` reads."""
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; choose one of {CONTROLLERS}")
    used = set(controller_kind(controller).components)
    return [g.name for g in groups if g.kind == COMPONENT and set(g.components) <= used]


def load_problem(
    checkpoint: str | os.PathLike | None = None,
    lyapunov: str | os.PathLike | None = None,
    controller: str = "policy",
    importance: str = "l2",
    max_coefficient: float = 0.95,
    planner: PlannerConfig | None = None,
    criteria: StabilityCriteria | None = None,
    criterion: str = "both",
    compensation: str = "none",
    ridge: float = DEFAULT_RIDGE,
    calibration_episodes: int = 32,
    seed: int = 0,
    calibrate: bool = False,
    check: Callable[[Layout], Any] | None = None,
) -> Problem:
    """The problem of pruning the agent at ``checkpoint`` (default: the shipped one) judged by the V at
    ``lyapunov`` (default ``<checkpoint>/lyapunov``) with ``criteria`` (default: those calibrated with that V) and
    the physical criteria calibrated with it; the search's short check asks for ``criterion``'s parts.
    ``planner`` replaces the agent's planner of the ``plan`` controller. A data-driven ``importance`` or a
    ``compensation`` other than ``"none"`` calibrates on ``calibration_episodes`` dense closed-loop episodes of the
    seed's calibration stream (``calibration.calibrate_agent``); ``calibrate`` asks for the calibration whatever
    needs it. ``check(layout)`` runs on the groups and the search space before the calibration (seconds to
    minutes), so input it refuses (``ValueError``) costs no calibration."""
    checkpoint = default_checkpoint_path() if checkpoint is None else checkpoint
    cfg, params = load_agent(checkpoint)
    lyap_cfg, v_variables, metadata = load_lyapunov(lyapunov if lyapunov is not None else lyapunov_path(checkpoint),
                                                    ref_params=params)
    criteria = load_criteria(metadata) if criteria is None else criteria
    physical = load_physical_criteria(metadata, controller)
    if planner is not None:
        cfg = dataclasses.replace(cfg, planner=planner)
    groups = find_groups(told_closed_loop_fn(TOLD(cfg.model)), params, *told_example_inputs(cfg.model))
    if check is not None:
        check(Layout(groups, SearchSpace.of(groups, searched_groups(groups, controller), max_coefficient)))
    env = agent_env(checkpoint)
    groups, comp, calibration, info = ranked_and_compensated(groups, params, cfg, env, controller, importance,
                                                             compensation, ridge, calibration_episodes, seed,
                                                             calibrate=calibrate)
    space = SearchSpace.of(groups, searched_groups(groups, controller), max_coefficient)
    setup = EvaluationSetup(groups, space, env, cfg, lyap_cfg, controller, criteria, criterion)
    return Problem(cfg, params, lyap_cfg, v_variables, setup, str(checkpoint), comp, None, calibration, info,
                   physical=physical)


def ranked_and_compensated(groups: GroupSet, params, cfg: TDMPCConfig, env: PendulumSwingup, controller: str,
                           importance: str, compensation: str, ridge: float, calibration_episodes: int, seed: int,
                           removed_first=None, calibrate: bool = False
                           ) -> tuple[GroupSet, Compensation | None, Calibration | None, dict]:
    """The groups ranked by ``importance`` on ``params`` and the ``compensation`` prepared for those ranks, from
    one calibration of ``params``' closed loop when either needs data (returned too, with a summary);
    ``removed_first``: see ``pruning.rank``."""
    info = {"importance": importance, "compensation": compensation, "ridge": ridge, "episodes": None}
    calibration = None
    if calibrate or importance in DATA_METHODS or compensation != "none":
        t0 = time.perf_counter()
        calibration = calibrate_agent(params, groups, cfg, env, controller, seed, calibration_episodes)
        info.update(episodes=calibration_episodes, seed_stream=CALIBRATION_STREAM,
                    rows={c.kernel: r for c, r in zip(calibration.consumers, calibration.rows)},
                    wall_s=round(time.perf_counter() - t0, 2))
    t0 = time.perf_counter()
    groups = rank(groups, params, importance, calibration=calibration, removed_first=removed_first)
    info["rank_wall_s"] = round(time.perf_counter() - t0, 2)
    return groups, prepare(groups, calibration, compensation, ridge), calibration, info


def with_base(problem: Problem, base, c, importance: str, compensation: str, ridge: float,
              calibration_episodes: int, seed: int) -> Problem:
    """The problem of pruning ``base`` (a pruned agent with coefficients ``c``, e.g. fine-tuned, at the dense
    shapes) further: recalibrated on its closed loop, its units re-ranked with the ones ``c`` removes first (any
    coefficient ≥ ``c`` removes them again), judged against the same dense agent and V."""
    groups, comp, calibration, info = ranked_and_compensated(problem.groups, base, problem.cfg, problem.setup.env,
                                                             problem.setup.controller, importance, compensation, ridge,
                                                             calibration_episodes, seed, removed_first=c)
    setup = dataclasses.replace(problem.setup, groups=groups)
    return dataclasses.replace(problem, setup=setup, compensation=comp, base=base, calibration=calibration,
                               pruning_info=info)


def component_params(groups: GroupSet, components, c=None) -> int:
    """Parameters of the leaves of ``components`` (paths ``<component>/…``), after compaction with ``c`` if given."""
    shapes = groups.leaf_shapes if c is None else compacted_shapes(groups, c)
    return sum(math.prod(shape) for path, shape in zip(groups.leaf_paths, shapes) if path.split("/")[0] in components)


def controller_sparsity(groups: GroupSet, c, controller: str) -> tuple[int, float]:
    """``(parameters ``controller`` reads, the fraction of them ``c`` removes)``."""
    comps = controller_kind(controller).components
    total = component_params(groups, comps)
    return total, 1.0 - component_params(groups, comps, np.asarray(c, np.float32)) / total


def certified_starts(problem: Problem, seed: int, stream: str, episodes: int, candidates: int) -> tuple[jax.Array, dict]:
    """``episodes`` keys whose episodes the *dense* agent completes stably under V, from ``candidates`` fixed keys.

    The shipped V certifies the dense loop on every one of 200 fresh starts (``experiments/results/
    lyapunov_validate``), so this now picks the first ``episodes`` keys in practice; ``dense_stable_fraction``
    reports it. Returns the keys and ``{"candidates", "certified", "dense_stable_fraction"}``;
    raises ``ValueError`` if fewer than ``episodes`` candidates are certified.
    """
    keys = episode_keys(seed, stream, candidates)
    dense = evaluate_coefficients(np.zeros((1, len(problem.groups)), np.float32), problem.params,
                                  problem.v_variables, keys, problem.setup)
    stable = np.asarray(dense["per_episode"]["stable"][0])
    chosen = np.flatnonzero(stable)[:episodes]
    if chosen.size < episodes:
        raise ValueError(f"the dense agent is stable under V in only {int(stable.sum())} of {candidates} candidate "
                         f"episodes, fewer than the {episodes} asked for; raise the candidates")
    info = {"candidates": candidates, "certified": int(stable.sum()), "dense_stable_fraction": float(stable.mean())}
    return keys[jnp.asarray(chosen)], info


def uniform_coefficients(problem: Problem | Layout, target: float, names: list[str] | None = None) -> np.ndarray:
    """Full coefficients: the smallest uniform coefficient of the groups ``names`` (default: the searched ones)
    reaching sparsity ``target``, the other groups 0 (ValueError if it can't)."""
    names = list(problem.space.names) if names is None else names
    c = coefficients_for_sparsity(target, problem.groups, which=names)
    if c.max() > problem.space.max_coefficient:
        raise ValueError(f"sparsity {100 * target:.1f} % needs a coefficient {c.max():.3f} on the groups {names}, "
                         f"above --max-coefficient {problem.space.max_coefficient}")
    return c


def matching_groups(problem: Problem | Layout, patterns: list[str] | None, flag: str) -> list[str]:
    """The searched groups whose names match any of the shell ``patterns`` (all of them for ``None``);
    ``ValueError`` naming ``flag`` if none does."""
    names = list(problem.space.names)
    if patterns is None:
        return names
    chosen = [n for n in names if any(fnmatch.fnmatchcase(n, p) for p in patterns)]
    if not chosen:
        raise ValueError(f"{flag} {' '.join(patterns)} match none of the searched groups {names}")
    return chosen
