"""The pruning-coefficient search (COM-PACT, Sec. "Pruning Coefficient Search"): where pruning meets the agent.

Layers, each importing only the ones above it:

- ``closed_loop``: the TD-MPC computation traced for pruning groups;
- ``space``: which groups are searched, and the bounded map from CMA-ES samples to coefficients;
- ``objective``: fitness, feasibility and ranking for Experiments I (sparsity band) and II (largest stable sparsity);
- ``evaluate``: one vmapped, jitted closed-loop evaluation of a whole population of masked controllers;
- ``problem``: the dense agent, its V, the groups and the V-certified starts, loaded together;
- ``cmaes``: the evosax CMA-ES loop with atomic checkpoints and exact ``resume``.
"""
