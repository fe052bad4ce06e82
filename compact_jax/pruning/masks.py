"""Coefficients → a mask pytree shaped like the params (COM-PACT, Sec. "Pruning Coefficient Search").

``params * mask`` is the pruned model with the dense shapes: every slice of a removed unit is zero. It is the
compacted model exactly wherever a removed unit contributes nothing once its weights are zero — true through
contractions, biases, ReLU/ELU/tanh, concatenations, flattening and ``KeptUnitsLayerNorm`` (``layers.py``), whose
statistics skip units with a zero scale. ``make_masks`` is jit-compatible with a traced ``c`` (a new ``c`` never
recompiles) and vmappable over a population of coefficient vectors.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from compact_jax.pruning.coefficients import axis_keeps, check_coefficients
from compact_jax.pruning.paths import check_params
from compact_jax.pruning.types import GroupSet


def make_masks(groups: GroupSet, params, c):
    """A pytree like ``params``: 1 where a parameter stays, 0 where coefficients ``c`` remove it (param dtypes)."""
    leaves = check_params(groups, params)
    keeps = axis_keeps(groups, check_coefficients(groups, c))
    masks = []
    for path, leaf in zip(groups.leaf_paths, leaves):
        shape = jnp.shape(leaf)
        mask = jnp.ones(shape, bool)
        for axis in range(len(shape)):
            if (path, axis) in keeps:
                mask = mask & keeps[(path, axis)].reshape([-1 if a == axis else 1 for a in range(len(shape))])
        masks.append(mask.astype(jnp.result_type(leaf)))
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(params), masks)
