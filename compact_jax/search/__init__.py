"""The pruning-coefficient search (COM-PACT, Sec. "Pruning Coefficient Search"): where pruning meets the agent.

Layers, each importing only the ones above it:

- ``closed_loop``: the TD-MPC computation traced for pruning groups;
- ``compacted``: compacted (physically smaller) agents, saved as agent checkpoints with their pruning plan;
- ``space``: which groups are searched, and the bounded map from CMA-ES samples to coefficients;
- ``objective``: fitness, feasibility and ranking for Experiments I (sparsity band) and II (largest stable sparsity);
- ``evaluate``: one vmapped, jitted closed-loop evaluation of a whole population of masked controllers — the one
  function of coefficients the search calls per generation;
- ``problem``: the dense agent, its V, the groups and the V-certified starts, loaded together;
- ``state``: the search's state (CMA-ES + history) as typed dataclasses, saved and loaded as one checkpoint;
- ``cmaes``: the evosax CMA-ES loop, resumable exactly;
- ``cache``: the verdict batches after the search, on disk under the digest of their inputs (resumable);
- ``select``: after the search, pure steps — candidates, selection and verification on fresh episodes — and the
  numbers of a finished experiment;
- ``boundary``: fallbacks, the bisection back-off toward the dense loop, the boundary curve and the margins;
- ``experiment``: Experiments I and II composed (``run_experiment``: search, select, verify, back off, save).

The experiment CLIs (``experiments.coefficient_search``) turn flags into its ``Settings`` and write the outputs once.
"""
