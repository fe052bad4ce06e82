"""Experiment I (COM-PACT, Sec. "Experiments"): a stable pruned controller with sparsity in a target band.

    python -m experiments.sparsity_target --out runs/sparsity_target [--target 0.10 --tolerance 0.01] [--seed 0]

The paper's target is ρ = 10 % with tolerance +1 %: the sparsity (removed / all 1,548,360 TOLD parameters) must
land in [10 %, 11 %] while V decreases monotonically to ≈ 0 in every episode; among such controllers the search
prefers the best return. CMA-ES starts from the uniform coefficient that reaches the band's middle on the searched
groups (``--start-groups``: on those only, the others at 0). A band that they cannot reach is refused before the
search.

Outputs as every coefficient search (``experiments.coefficient_search``): ``results.json``, ``search/``
(resumable), ``search_progress.png``, ``lyapunov_dense_vs_pruned.png`` and ``pruned_model/``.
``results.json`` adds ``target`` and ``in_target`` to the shared fields (``found``, ``sparsity``,
``controller_sparsity``, ``coefficients``, ``stable``, ``verification``, ...). Exits with status 1 when the search
found no feasible controller (the best one it saw is still verified, saved and reported).
"""

from __future__ import annotations

import argparse
import math

from compact_jax.paper import EXPERIMENT_I_TARGET, EXPERIMENT_I_TOLERANCE
from compact_jax.search.objective import Objective
from experiments import cli
from compact_jax.search.problem import matching_groups, uniform_coefficients
from experiments.coefficient_search import add_search_args, finish, run_search, write_outputs


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser("python -m experiments.sparsity_target", __doc__)
    p.add_argument("--target", type=cli.fraction, default=EXPERIMENT_I_TARGET,
                   help=f"target sparsity ρ as a fraction (default {EXPERIMENT_I_TARGET}, the paper's)")
    p.add_argument("--tolerance", type=cli.positive_float, default=EXPERIMENT_I_TOLERANCE,
                   help=f"the band is [target, target + tolerance] (default {EXPERIMENT_I_TOLERANCE}: [10 %%, 11 %%])")
    p.add_argument("--start-groups", nargs="+", default=None,
                   help="shell patterns of the groups whose uniform coefficient reaching the band's middle is CMA's "
                        "start (default: every searched group; with --controller plan e.g. 'dynamics/*' 'reward/*' "
                        "'q1/*' 'q2/*', the groups only the planner reads)")
    add_search_args(p)
    return p


def run(args) -> dict:
    low, high = args.target, args.target + args.tolerance
    if not (math.isfinite(low) and math.isfinite(high) and 0.0 < low < high < 1.0):
        raise ValueError(f"the band [{low}, {high}] from --target/--tolerance must satisfy 0 < low < high < 1")
    objective = Objective.sparsity_target(low, high)

    def start(pb):
        names = matching_groups(pb, args.start_groups, "--start-groups")
        return uniform_coefficients(pb, (low + high) / 2, names)[list(pb.space.searched)]

    experiment = run_search(args, objective, start, "sparsity_target")
    write_outputs(experiment, args)
    result = experiment.result
    return finish(result, f"target band [{100 * low:.1f} %, {100 * high:.1f} %]: sparsity "
                          f"{100 * result['sparsity']:.2f} % {'inside' if result['in_target'] else 'OUTSIDE'}")


main = cli.command(build_parser, run)


if __name__ == "__main__":
    main()
