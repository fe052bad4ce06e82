"""Which MPPI planner judges the ``plan`` controller: the one the search evaluates with and the one that verifies.

COM-PACT judges the agent that plans with TOLD (MPPI, Hansen et al. 2022). The agent's own planner (``"full"``:
6 iterations of 512 + 25 samples, horizon 5, 25.2 GFLOP a step) is what a GPU search uses; a CPU can afford a
search only with ``PlannerConfig.light()`` (``"light"``: 3 × (256 + 12), ≈ 4× fewer FLOPs, ≈ 9 s per
controller-episode on 2 cores). The CPU fallback searches and selects with the light planner and verifies the pick
with the full one on fresh episodes, beside the dense agent with the same planner: the problem the search solves
and the problem that verifies differ only in ``cfg.planner`` (``with_planner``). ``results.json`` names both
(``planner_entry``: ``searched_with``, ``verified_with``).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

from compact_jax.search.problem import Problem
from compact_jax.tdmpc.checkpoint import read_agent_config
from compact_jax.tdmpc.config import PlannerConfig
from compact_jax.tdmpc.controller import controller_kind

PLANNERS = ("full", "light")  # the agent's own planner, PlannerConfig.light()


def agent_planner(checkpoint: str | os.PathLike | None = None) -> PlannerConfig:
    """The planner of the agent at ``checkpoint`` (default: the shipped one), from its metadata."""
    return read_agent_config(checkpoint).planner


def planner_config(name: str, agent: PlannerConfig, matmul: str = "float32") -> PlannerConfig:
    """The planner called ``name`` (``PLANNERS``) of an agent whose own planner is ``agent``, with ``matmul``
    (``PlannerConfig.matmul``) as its MLPs' matrix-product precision."""
    if name not in PLANNERS:
        raise ValueError(f"unknown planner {name!r}; choose one of {PLANNERS}")
    return dataclasses.replace(agent if name == "full" else PlannerConfig.light(), matmul=matmul)


def with_planner(problem: Problem, planner: PlannerConfig) -> Problem:
    """``problem`` with the ``plan`` controller planning with ``planner`` (everything else the same)."""
    cfg = dataclasses.replace(problem.cfg, planner=planner)
    return dataclasses.replace(problem, cfg=cfg, setup=dataclasses.replace(problem.setup, cfg=cfg))


def planner_entry(problem: Problem, name: str) -> dict[str, Any]:
    """How ``problem`` judges a controller, for ``results.json``: the controller and, for ``plan``, the planner's
    name and settings."""
    controller = problem.setup.controller
    if not controller_kind(controller).plans:
        return {"controller": controller}
    return {"controller": controller, "planner": name, "settings": dataclasses.asdict(problem.cfg.planner)}
