"""Trace a function of a params pytree into a resolved ``DimGraph`` (DepGraph, Fang et al., CVPR 2023, Sec. 3).

``jax.make_jaxpr(fn)(params, *example_args)`` gives the computation; the walk applies each equation's rule from
``rules.py``, recursing into nested jaxprs with fresh nodes per call site (a jitted ``relu`` shared by two layers
must not tie them). The axes of ``example_args`` and of every output are fixed: observation channels, actions and
scalar heads are not prunable. Trace the closed loop — a plan or a multi-step latent rollout — so that a dynamics
model's output meets the layers that read the latent, and joins their group.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
from jax.extend import core

from compact_jax.pruning.graph import DimGraph, Dims, Resolution
from compact_jax.pruning.rules import rule_for


def _shape(v) -> tuple[int, ...]:
    return tuple(int(n) for n in getattr(v.aval, "shape", ()))


class _Walker:
    """The walk's context (``rules.Context``): the graph, the current loop multiplier and an equation counter."""

    def __init__(self, graph: DimGraph):
        self.graph = graph
        self.multiplier = 1
        self.time = 0

    def cost(self, coeff: int, axes: tuple[np.ndarray, ...]) -> None:
        self.graph.cost(self.multiplier, coeff, tuple(axes))

    def call(self, jaxpr: core.Jaxpr, ins: list[Dims], multiplier: int = 1) -> list[Dims]:
        """Walk ``jaxpr`` with its inputs bound to ``ins``; returns the ``Dims`` of its outputs.

        Captured constants are fixed: a compacted model could not shrink them.
        """
        if len(ins) != len(jaxpr.invars):
            raise ValueError(f"jaxpr takes {len(jaxpr.invars)} inputs, got {len(ins)}")
        env: dict = {}
        for v in jaxpr.constvars:
            env[v] = self.graph.value(_shape(v))
            self.graph.fix_value(env[v])
        env.update(zip(jaxpr.invars, ins))
        outer = self.multiplier
        self.multiplier = outer * multiplier
        try:
            for eqn in jaxpr.eqns:
                rule = rule_for(eqn.primitive.name)
                self.time += 1
                outs = rule(self, eqn, [self._read(env, v) for v in eqn.invars])
                env.update(zip(eqn.outvars, outs))
        finally:
            self.multiplier = outer
        return [self._read(env, v) for v in jaxpr.outvars]

    def _read(self, env: dict, v) -> Dims:
        if isinstance(v, core.Literal):
            return self.graph.value(_shape(v))
        return env[v]


@dataclasses.dataclass(frozen=True)
class Trace:
    """A traced function: its graph, the resolved components and the node arrays of every params leaf."""

    graph: DimGraph
    resolution: Resolution
    param_dims: tuple[Dims, ...]


def trace(fn, params, *example_args) -> Trace:
    """Trace ``fn(params, *example_args)`` and resolve its dependency graph."""
    closed = jax.make_jaxpr(fn)(params, *example_args)
    n_params = len(jax.tree_util.tree_leaves(params))
    graph = DimGraph()
    walker = _Walker(graph)
    ins = [graph.value(_shape(v)) for v in closed.jaxpr.invars]
    for dims in ins[n_params:]:
        graph.fix_value(dims)
    for dims in walker.call(closed.jaxpr, ins):
        graph.fix_value(dims)
    return Trace(graph=graph, resolution=graph.resolve(), param_dims=tuple(ins[:n_params]))
