"""Compacted TD-MPC agents: physically smaller TOLD models that run, plan and save like the dense one.

    groups = find_groups(told_closed_loop_fn(TOLD(cfg.model)), params, *told_example_inputs(cfg.model))
    small_cfg, small = compacted_agent(cfg, params, groups, c)
    plan(small, obs, state, key, small_cfg)          # the planner and policy_action take it as any agent
    save_agent(path, small_cfg, small)               # the widths travel in the config; load_agent checks them

``compact`` removes the pruned units and reports every module's width; the returned config carries those widths
(``ModelConfig.widths``), so ``TOLD(small_cfg.model)`` is the compacted model, equal to the masked dense one (see
``compact_jax.pruning.masks``). Groups traced from the closed loop may prune the latent (the coupling group of
``encoder/Dense_0`` and ``dynamics/Dense_2``); the observation and action sizes never change.
"""

from __future__ import annotations

import jax
import numpy as np

from compact_jax.pruning import GroupSet, compact
from compact_jax.pruning.paths import leaf_paths
from compact_jax.tdmpc.config import TDMPCConfig
from compact_jax.tdmpc.model import abstract_params


def compacted_agent(cfg: TDMPCConfig, params, groups: GroupSet, c) -> tuple[TDMPCConfig, dict]:
    """``(config, params)`` of the agent ``(cfg, params)`` with the units that coefficients ``c`` remove gone.

    ``groups``: found for ``params`` (e.g. from ``told_closed_loop_fn``); ``c``: one concrete coefficient per group.
    Raises ``ValueError`` when the groups would cut the model into widths a TOLD cannot have (e.g. groups traced
    from a single forward pass that prune the encoder's latent but not the dynamics output).
    """
    small, widths = compact(groups, params, c)
    small_cfg = cfg.replace(model=cfg.model.with_widths(widths))
    expected = abstract_params(small_cfg.model)
    found = {p: tuple(np.shape(x)) for p, x in zip(leaf_paths(small), jax.tree_util.tree_leaves(small))}
    want = {p: tuple(x.shape) for p, x in zip(leaf_paths(expected), jax.tree_util.tree_leaves(expected))}
    if found != want:
        bad = sorted(p for p in set(found) | set(want) if found.get(p) != want.get(p))
        raise ValueError(
            f"the compacted params do not fit a TOLD at widths {dict(small_cfg.model.widths)}: "
            + ", ".join(f"{p}: {found.get(p)} != {want.get(p)}" for p in bad[:5])
        )
    return small_cfg, small
