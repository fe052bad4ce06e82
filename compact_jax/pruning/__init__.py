"""Component-aware structured pruning of any function of a Flax params pytree (COM-PACT; DepGraph).

    groups = find_groups(fn, params, *example_args)     # jaxpr dependency analysis → GroupSet
    masks = make_masks(groups, params, c)                # jit/vmap-able in c (one coefficient per group)
    pruned = masked_params(groups, params, c)            # params * masks
    s = sparsity(groups, params, c)                      # exact removed / total parameters
    small, widths = compact(groups, params, c)           # physically smaller params + module widths
    cal = calibrate(fn, params, *batch)                  # input moments of every layer that reads a unit
    comp = prepare(groups, cal, "lstsq")                 # the refit, factored once for the groups' ranks
    pruned = pruned_params(groups, params, c, comp)      # masked, the consumers refit (jit/vmap-able in c)

Generic: nothing here knows TD-MPC. Trace the closed loop (a plan or a multi-step latent rollout) so that a
dynamics model's output joins the latent group.
"""

from compact_jax.pruning.calibration import Calibration, Consumer, calibrate, find_consumers
from compact_jax.pruning.coefficients import check_coefficients, kept_units, round_kept_units
from compact_jax.pruning.compaction import compact, compacted_shapes, expand, module_widths
from compact_jax.pruning.compensation import COMPENSATIONS, Compensation, compensate, prepare, pruned_params
from compact_jax.pruning.flops import count_flops
from compact_jax.pruning.groups import find_groups
from compact_jax.pruning.importance import METHODS, rank, unit_scores
from compact_jax.pruning.io import load_compacted, save_compacted
from compact_jax.pruning.latency_model import LatencyModel
from compact_jax.pruning.masks import make_masks, masked_params, unit_masks
from compact_jax.pruning.paths import leaf_paths
from compact_jax.pruning.sparsity import coefficients_for_sparsity, removed_params, sparsity
from compact_jax.pruning.types import COMPONENT, COUPLING, Group, GroupMember, GroupSet, PruningPlan

__all__ = [
    "COMPENSATIONS",
    "COMPONENT",
    "COUPLING",
    "METHODS",
    "Group",
    "GroupMember",
    "GroupSet",
    "LatencyModel",
    "Calibration",
    "Compensation",
    "Consumer",
    "PruningPlan",
    "check_coefficients",
    "calibrate",
    "coefficients_for_sparsity",
    "compact",
    "compensate",
    "compacted_shapes",
    "count_flops",
    "expand",
    "find_consumers",
    "find_groups",
    "kept_units",
    "leaf_paths",
    "load_compacted",
    "make_masks",
    "masked_params",
    "module_widths",
    "prepare",
    "pruned_params",
    "rank",
    "round_kept_units",
    "removed_params",
    "save_compacted",
    "sparsity",
    "unit_masks",
    "unit_scores",
]
