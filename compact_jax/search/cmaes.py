"""The coefficient search: evosax CMA-ES over the pruning coefficients (COM-PACT, Sec. "Pruning Coefficient
Search").

Each generation CMA-ES (evosax 0.3, ``evosax.algorithms.CMA_ES``; it minimises) asks for a population of samples
``x``, the search space maps them to coefficients ``c``, one call evaluates the whole population
(``evaluate(c) -> {"sparsity", "aggregate"}``, e.g. ``evaluate.make_evaluator``), and CMA is told their fitness
(``objective.Objective``). The ``SearchState`` (``search.state``) records the generation; after each one it is
written to ``checkpoint_dir`` (``save_search``, atomically), from which ``resume=True`` continues exactly:
generation ``g`` draws with ``fold_in(key, g)``, so a resumed run equals an uninterrupted one. With a
``time_budget`` the loop stops cleanly between generations (checkpointed) before one that would likely end after it,
so a long search runs in chunks of bounded wall time (a device call each) and resumes where it stopped.
The population is evaluated in ``config.blocks`` blocks (``search.sharding.in_blocks``: one per device where there
are several; the same numbers on one device and on many).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from evosax.algorithms import CMA_ES
from tqdm.auto import tqdm

from compact_jax.streams import stream_key
from compact_jax.presets import preset
from compact_jax.search.evaluate import Evaluator
from compact_jax.search.objective import Objective
from compact_jax.search.sharding import in_blocks
from compact_jax.search.space import SearchSpace
from compact_jax.search.state import SEARCH_FORMAT, SearchState, load_search, save_search


@dataclasses.dataclass(frozen=True)
class SearchConfig:
    """CMA-ES settings. ``std_init`` is in sample units (``c = c_max(1 + sin x)/2``: 0.3 moves c by ≈ ±0.14 around
    0.5 c_max). ``episodes``: closed-loop episodes (fixed starts) per controller per generation. ``blocks``: the
    population is evaluated in this many equal blocks, one per device where there are several
    (``sharding.in_blocks``; a result depends on it at the level of float rounding, so it is a setting)."""

    population: int = 32
    generations: int = 20
    std_init: float = 0.3
    episodes: int = 3
    blocks: int = 1

    def __post_init__(self):
        if self.blocks < 1:
            raise ValueError(f"blocks must be >= 1, got {self.blocks}")
        if self.population < 4:
            raise ValueError(f"population must be >= 4 for CMA-ES, got {self.population}")
        if self.generations < 1 or self.episodes < 1:
            raise ValueError(f"generations and episodes must be >= 1, got {self.generations}, {self.episodes}")
        if not self.std_init > 0:
            raise ValueError(f"std_init must be > 0, got {self.std_init}")

    @preset
    def cpu(cls) -> SearchConfig:
        """A 2-core CPU budget: 32 controllers × 3 episodes per generation (≈ 9 s with the policy controller), 12
        generations (the quick start's: the best feasible sparsity moves < 0.5 % of TOLD after the 10th)."""
        return cls(generations=12)

    @preset
    def gpu(cls) -> SearchConfig:
        """Hundreds of controllers per generation, as in the paper."""
        return cls(population=256, generations=40, episodes=5)

    @preset
    def cpu_plan(cls) -> SearchConfig:
        """The planner on a 2-core CPU (with ``--planner light``, ≈ 9 s per controller-episode): 8 controllers × 2
        episodes × 8 generations = 128 controller-episodes, ≈ 20 minutes of search."""
        return cls(population=8, generations=8, episodes=2)

    @preset
    def gpu_plan(cls) -> SearchConfig:
        """The full planner on one H100/H200 (≈ 1,300 controller-episodes per minute at P = 256): 128 × 4 × 20 =
        10,240 controller-episodes, ≈ 8 minutes, i.e. two chunks of ``--time-budget``."""
        return cls(population=128, generations=20, episodes=4)

    @preset
    def tiny(cls) -> SearchConfig:
        """For tests."""
        return cls(population=4, generations=2, episodes=1)


def _settings(space: SearchSpace, objective: Objective, config: SearchConfig, seed: int, mean_x) -> dict:
    return {
        "format": SEARCH_FORMAT,
        "seed": seed,
        "search": dataclasses.asdict(config),
        "objective": dataclasses.asdict(objective),
        "space": {"searched": list(space.names), "max_coefficient": space.max_coefficient},
        "initial_x": [round(float(v), 6) for v in np.asarray(mean_x)],
    }


def run_cmaes(
    evaluate: Evaluator,
    space: SearchSpace,
    objective: Objective,
    config: SearchConfig,
    seed: int,
    initial_c,
    checkpoint_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    extra_settings: dict | None = None,
    time_budget: float | None = None,
    started: float | None = None,
    devices=None,
) -> SearchState:
    """Run (or, with ``resume``, continue) the search to ``config.generations``; returns its ``SearchState`` (also
    saved in ``checkpoint_dir`` after every generation).

    ``initial_c``: the searched groups' coefficients at which CMA's mean starts (``space.dim`` values).
    ``extra_settings``: more of what a resumed search must share (e.g. how candidates are pruned), JSON.
    ``time_budget``: seconds from ``started`` (a ``time.perf_counter()``, default now): stop before a generation
    that would likely end later (1.5 × the slowest one of this call after its first, which compiles; at least one
    generation runs), with fewer than ``config.generations`` done (``SearchState.generations_done``); continue with ``resume=True``.
    ``devices``: those the ``config.blocks`` blocks are spread over (default ``jax.devices()``).
    """
    started = time.perf_counter() if started is None else started
    evaluate = in_blocks(evaluate, config.blocks, devices)
    mean_x = jnp.asarray(space.sample_for(initial_c))
    settings = {**_settings(space, objective, config, seed, mean_x), **(extra_settings or {})}
    es = CMA_ES(population_size=config.population, solution=jnp.zeros(space.dim))
    params = es.default_params.replace(std_init=config.std_init)
    k_init, key = jax.random.split(stream_key(seed, "cmaes"))
    ask, tell = jax.jit(es.ask), jax.jit(es.tell)
    directory = Path(checkpoint_dir) if checkpoint_dir is not None else None
    state = SearchState(settings=settings, cma=es.init(k_init, mean_x, params))
    if resume:
        if directory is None:
            raise ValueError("resume needs a checkpoint_dir")
        state = load_search(directory, settings, state.cma)
    start, walls = state.generations_done, []
    with tqdm(total=config.generations, initial=start, desc="CMA-ES", unit="gen", disable=not progress) as bar:
        for gen in range(start, config.generations):
            t0 = time.perf_counter()
            if time_budget is not None and walls and t0 - started + 1.5 * max(walls[1:] or walls) > time_budget:
                break
            k_ask, k_tell = jax.random.split(jax.random.fold_in(key, gen))
            x, cma = ask(k_ask, state.cma, params)
            c = space.coefficients(x)
            out = evaluate(c)
            s, m = out["sparsity"], out["aggregate"]
            fitness = objective.fitness(s, m)
            cma, _ = tell(k_tell, x, fitness, cma, params)
            jax.block_until_ready((out, cma))  # dispatch is asynchronous: time the generation, not its launch
            state = state.add_generation(gen, x, c, s, m, fitness, objective.feasible(s, m), objective.score(s, m),
                                         cma, time.perf_counter() - t0)
            if directory is not None:
                save_search(directory, state)
            walls.append(time.perf_counter() - t0)
            row, best_feasible = state.rows[-1], state.best_feasible
            bar.set_postfix(best=f"{row.fitness_best:.2f}", feasible=row.feasible,
                            s_feasible="-" if best_feasible is None else f"{100 * best_feasible.sparsity:.1f}%")
            bar.update(1)
    return state
