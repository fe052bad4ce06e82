"""The state of a coefficient search: the CMA-ES state and what every generation found, as typed dataclasses.

Like evosax's ``State``, a ``SearchState`` is immutable: ``add_generation`` returns the state after one more
generation. It is saved (``save_search``) as one ``compact_jax.checkpoint`` folder — the CMA-ES state as arrays, the
history as JSON metadata, written together or not at all — plus ``history.json`` beside it for people;
``load_search`` checks the folder, refuses a non-finite CMA-ES state and a search made with other settings.

History: per generation a ``GenerationRow``; every evaluated controller's sparsity, stable fraction, return and
feasibility (``Evaluated``); each generation's best feasible controller (``candidates``, for a selection on fresh
episodes); the best feasible one by score (``best_feasible``, ``None`` if none yet) and the best overall by fitness
(``best``).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
from flax import serialization

from compact_jax import checkpoint
from compact_jax.io import atomic_write_json
from compact_jax.lyapunov.metrics import controller_entry

CHECKPOINT_DIR = "checkpoint"  # CMA state + history in one checkpoint folder: written together or not at all
HISTORY_FILE = "history.json"  # the same history, for people
SEARCH_FORMAT = "compact_jax.search.cmaes"
FORMAT_VERSION = 2  # 1: one msgpack file (before compact_jax.checkpoint)
# CMA-ES state fields that must be finite for a search to go on (best_fitness starts at +inf)
_FINITE_CMA_FIELDS = ("mean", "std", "p_std", "p_c", "C", "B", "D")


@dataclasses.dataclass(frozen=True)
class Candidate:
    """One evaluated controller: its generation, CMA sample ``x``, coefficients ``c`` (every group), sparsity,
    fitness, Lyapunov ``metrics`` (``controller_entry``) and, among feasible ones, its ``score``."""

    generation: int
    x: list[float]
    c: list[float]
    sparsity: float
    fitness: float
    metrics: dict[str, Any]
    score: float | None = None

    @classmethod
    def of(cls, generation: int, i: int, x, c, sparsity, aggregate: dict, fitness, score=None) -> Candidate:
        """Controller ``i`` of a generation's population arrays."""
        return cls(generation, np.asarray(x[i]).tolist(), np.asarray(c[i]).tolist(), float(sparsity[i]),
                   float(fitness[i]), controller_entry(aggregate, i), None if score is None else float(score[i]))

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        if self.score is None:
            del d["score"]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Candidate:
        return cls(**d)


@dataclasses.dataclass(frozen=True)
class GenerationRow:
    """One generation's summary (its best and mean fitness, sparsity, feasible count, the best feasible so far)."""

    generation: int
    fitness_best: float
    fitness_mean: float
    sparsity_of_best: float
    sparsity_mean: float
    feasible: int
    stable_fraction_mean: float
    best_feasible_sparsity: float | None
    best_feasible_return: float | None
    cma_std: float
    wall_s: float


@dataclasses.dataclass(frozen=True)
class Evaluated:
    """Every controller the search evaluated, in order (for the progress figure)."""

    generation: tuple[int, ...] = ()
    sparsity: tuple[float, ...] = ()
    stable_fraction: tuple[float, ...] = ()
    return_mean: tuple[float, ...] = ()
    feasible: tuple[bool, ...] = ()

    def __len__(self) -> int:
        return len(self.sparsity)


@dataclasses.dataclass(frozen=True)
class SearchState:
    """A search after ``generations_done`` generations: its ``settings`` (what a resumed search must share), the
    evosax CMA-ES state ``cma`` and the history."""

    settings: dict[str, Any]
    cma: Any
    rows: tuple[GenerationRow, ...] = ()
    candidates: tuple[Candidate, ...] = ()
    best: Candidate | None = None
    best_feasible: Candidate | None = None
    evaluated: Evaluated = Evaluated()

    @property
    def generations_done(self) -> int:
        return len(self.rows)

    def add_generation(self, generation: int, x, c, sparsity, aggregate: dict, fitness, feasible, score, cma,
                       wall_s: float) -> SearchState:
        """The state after ``generation``: population samples ``x``, coefficients ``c``, ``sparsity``, Lyapunov
        ``aggregate`` metrics, ``fitness``, ``feasible`` and ``score`` (P,) each; ``cma`` the state CMA-ES was told
        into; ``wall_s`` the generation's wall time."""
        fitness, feasible = np.asarray(fitness), np.asarray(feasible)
        i_best = int(np.nanargmin(fitness))
        best = self.best
        if best is None or fitness[i_best] < best.fitness:
            best = Candidate.of(generation, i_best, x, c, sparsity, aggregate, fitness)
        candidates, best_feasible = self.candidates, self.best_feasible
        if feasible.any():
            masked = np.where(feasible, np.asarray(score), np.inf)
            i = int(np.argmin(masked))
            candidate = Candidate.of(generation, i, x, c, sparsity, aggregate, fitness, masked)
            candidates = (*candidates, candidate)
            if best_feasible is None or candidate.score < best_feasible.score:
                best_feasible = candidate
        s = np.asarray(sparsity)
        evaluated = Evaluated(
            generation=(*self.evaluated.generation, *[generation] * len(fitness)),
            sparsity=(*self.evaluated.sparsity, *s.round(6).tolist()),
            stable_fraction=(*self.evaluated.stable_fraction,
                             *np.asarray(aggregate["stable_fraction"]).round(4).tolist()),
            return_mean=(*self.evaluated.return_mean, *np.asarray(aggregate["return_mean"]).round(2).tolist()),
            feasible=(*self.evaluated.feasible, *feasible.tolist()),
        )
        row = GenerationRow(
            generation=generation,
            fitness_best=float(fitness[i_best]),
            fitness_mean=float(np.nanmean(fitness)),
            sparsity_of_best=float(s[i_best]),
            sparsity_mean=float(np.mean(sparsity)),  # the array's own mean (a jax array's is not numpy's)
            feasible=int(feasible.sum()),
            stable_fraction_mean=float(np.mean(aggregate["stable_fraction"])),
            best_feasible_sparsity=None if best_feasible is None else best_feasible.sparsity,
            best_feasible_return=None if best_feasible is None else best_feasible.metrics["return_mean"],
            cma_std=float(cma.std),
            wall_s=round(wall_s, 3),
        )
        return dataclasses.replace(self, cma=cma, rows=(*self.rows, row), candidates=candidates, best=best,
                                   best_feasible=best_feasible, evaluated=evaluated)

    # -- JSON --------------------------------------------------------------------------------------------------
    def history(self) -> dict[str, Any]:
        """The JSON history (``history.json``): everything but the CMA-ES arrays."""
        return {
            "settings": self.settings,
            "generations_done": self.generations_done,
            "rows": [dataclasses.asdict(r) for r in self.rows],
            "best_feasible": None if self.best_feasible is None else self.best_feasible.to_dict(),
            "candidates": [c.to_dict() for c in self.candidates],
            "best": None if self.best is None else self.best.to_dict(),
            "evaluated": {k: list(v) for k, v in dataclasses.asdict(self.evaluated).items()},
        }

    @classmethod
    def from_history(cls, history: dict[str, Any], cma) -> SearchState:
        """Inverse of ``history`` (with the CMA-ES state restored beside it); ``ValueError`` if malformed."""
        try:
            candidate = lambda d: None if d is None else Candidate.from_dict(d)  # noqa: E731
            state = cls(
                settings=history["settings"],
                cma=cma,
                rows=tuple(GenerationRow(**r) for r in history["rows"]),
                candidates=tuple(Candidate.from_dict(c) for c in history["candidates"]),
                best=candidate(history["best"]),
                best_feasible=candidate(history["best_feasible"]),
                evaluated=Evaluated(**{k: tuple(v) for k, v in history["evaluated"].items()}),
            )
        except (KeyError, TypeError, AttributeError) as e:
            raise ValueError(f"malformed search history ({e!r})") from e
        if history.get("generations_done") != state.generations_done:
            raise ValueError("malformed search history (generations_done and rows differ)")
        return state


# -- save / load -----------------------------------------------------------------------------------------------
def save_search(directory: str | Path, state: SearchState) -> Path:
    """Write ``state`` into ``directory``: the checkpoint folder and ``history.json``."""
    directory = Path(directory)
    tree = serialization.to_state_dict(state.cma)
    history = state.history()
    metadata = {"format": SEARCH_FORMAT, "version": FORMAT_VERSION, "arrays": checkpoint.tree_shapes(tree),
                "history": history}
    path = checkpoint.save(directory / CHECKPOINT_DIR, metadata, {"state": tree})
    atomic_write_json(directory / HISTORY_FILE, history)
    return path


def require_checkpoint(directory: str | Path) -> Path:
    """The search checkpoint folder in ``directory`` (``FileNotFoundError`` if there is none to resume)."""
    path = Path(directory) / CHECKPOINT_DIR
    if not path.is_dir():
        raise FileNotFoundError(f"--resume: no search checkpoint in {str(directory)!r} (no {CHECKPOINT_DIR}/ folder)")
    return path


def check_resumable(directory: str | Path, expected: dict) -> None:
    """Before any work: the checkpoint in ``directory`` is there, readable, and was written with the settings in
    ``expected`` (a part of the settings, those known from the flags alone; ``load_search`` checks them all)."""
    path = require_checkpoint(directory)
    metadata = checkpoint.read_metadata(path, SEARCH_FORMAT, FORMAT_VERSION, "search checkpoint")
    history = metadata.get("history")
    if not isinstance(history, dict) or not isinstance(history.get("settings"), dict):
        raise ValueError(f"--resume: the search checkpoint {str(path)!r} is corrupt: no settings in its metadata")
    found = comparable(history["settings"])
    want = comparable({**{k: found.get(k) for k in found if k not in expected}, **expected})
    diff = sorted(k for k in expected if found.get(k) != want.get(k))
    if diff:
        raise ValueError(f"--resume: the checkpoint in {str(directory)!r} was written with other settings ({diff}); "
                         "resume with the flags it was started with, or start again with another --out")
    check_search_files(directory)


def check_search_files(directory: str | Path) -> None:
    """Before any work (``check_resumable``, without the problem that ``load_search`` needs): the search checkpoint
    in ``directory`` holds the arrays its metadata lists, readable, shaped as a CMA-ES state of one dimension n
    (``mean``, ``p_std``, ``p_c``, ``D`` (n,), ``C``, ``B`` (n, n), a scalar ``std`` and ``generation_counter``)
    and finite; its history is well-formed, with finite solutions of n samples, and as many generations as the
    state; ``history.json`` beside it, if there, is a readable history too. ``ValueError`` naming the file and
    what is wrong."""
    directory = Path(directory)
    path = require_checkpoint(directory)
    where = f"--resume: the search checkpoint {str(path)!r}"
    metadata = checkpoint.read_metadata(path, SEARCH_FORMAT, FORMAT_VERSION, "search checkpoint")
    arrays = metadata.get("arrays")
    if not (isinstance(arrays, dict) and all(isinstance(v, list) and all(isinstance(n, int) and not isinstance(
            n, bool) and n >= 0 for n in v) for v in arrays.values())):
        raise ValueError(f"{where} is corrupt: no array layout in its {checkpoint.METADATA}")
    stored = checkpoint.restore(path, "state", arrays, check_finite=False)
    missing = sorted({*_FINITE_CMA_FIELDS, "generation_counter"} - set(stored))
    if missing:
        raise ValueError(f"{where} is corrupt: its state/ lacks the CMA-ES arrays {missing}")
    n = np.shape(stored["mean"])[0] if np.ndim(stored["mean"]) == 1 else -1
    shapes = {"mean": (n,), "p_std": (n,), "p_c": (n,), "D": (n,), "C": (n, n), "B": (n, n), "std": (),
              "generation_counter": ()}
    wrong = sorted(k for k, shape in shapes.items() if n < 1 or np.shape(stored[k]) != shape)
    if wrong:
        raise ValueError(f"{where} is corrupt: its state/ arrays {wrong} are not shaped as a CMA-ES state "
                         f"({ {k: list(np.shape(stored[k])) for k in wrong} })")
    bad = checkpoint.non_finite({k: stored[k] for k in _FINITE_CMA_FIELDS})
    if bad:
        raise ValueError(f"{where} holds a non-finite CMA-ES state ({bad}); start again with another --out")
    history = metadata.get("history")
    if not isinstance(history, dict):
        raise ValueError(f"{where} is corrupt: no history in its {checkpoint.METADATA}")
    state = _checked_history(history, n, f"{where} is corrupt")
    if state.generations_done != int(stored["generation_counter"]):
        raise ValueError(f"{where} is inconsistent: its history has {state.generations_done} generations, its "
                         f"CMA-ES state {int(stored['generation_counter'])}")
    people = directory / HISTORY_FILE
    if people.exists():
        try:
            text = json.loads(people.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"--resume: {str(people)!r} is corrupt: unreadable ({e})") from None
        if not isinstance(text, dict):
            raise ValueError(f"--resume: {str(people)!r} is corrupt: not a search history")
        _checked_history(text, n, f"--resume: {str(people)!r} is corrupt")


def _checked_history(history: dict, n: int, corrupt: str) -> SearchState:
    """``history`` as a ``SearchState`` (without the CMA-ES arrays), its solutions finite, their samples ``n``
    long and their coefficients one length (``ValueError`` starting with ``corrupt``)."""
    try:
        state = SearchState.from_history(history, None)
    except ValueError as e:
        raise ValueError(f"{corrupt}: {e}") from None
    found = [("best", state.best), ("best_feasible", state.best_feasible),
             *((f"candidate {i}", c) for i, c in enumerate(state.candidates))]
    lengths = set()
    for name, cand in found:
        if cand is None:
            continue
        try:
            x, c = np.asarray(cand.x, np.float64), np.asarray(cand.c, np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{corrupt}: the solution {name} is not numbers") from None
        if x.shape != (n,) or c.ndim != 1:
            raise ValueError(f"{corrupt}: the solution {name} has {list(x.shape)} samples, the CMA-ES state {n}")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(c))):
            raise ValueError(f"{corrupt}: it holds a non-finite solution ({name}); start again with another --out")
        lengths.add(c.shape[0])
    if len(lengths) > 1:
        raise ValueError(f"{corrupt}: its solutions have coefficient vectors of lengths {sorted(lengths)}")
    return state


def comparable(settings: dict) -> dict:
    """Settings a resumed search must share: all but the number of generations (a search may be extended); a
    search saved before ``SearchConfig.blocks`` existed evaluated one block."""
    search = {"blocks": 1, **{k: v for k, v in settings.get("search", {}).items() if k != "generations"}}
    return {**settings, "search": search}


def load_search(directory: str | Path, settings: dict, cma_template) -> SearchState:
    """The search saved in ``directory``, checked: its settings must be ``settings`` (up to the generations), its
    CMA-ES state (shaped like ``cma_template``) finite and consistent with the history."""
    path = require_checkpoint(directory)
    where = f"--resume: the search checkpoint {str(path)!r}"
    metadata = checkpoint.read_metadata(path, SEARCH_FORMAT, FORMAT_VERSION, "search checkpoint")
    history = metadata.get("history")
    if not isinstance(history, dict):
        raise ValueError(f"{where} is corrupt: no history in its metadata")
    expected = serialization.to_state_dict(cma_template)
    stored = checkpoint.restore(path, "state", checkpoint.tree_shapes(expected), check_finite=False)
    bad = checkpoint.non_finite({k: stored[k] for k in _FINITE_CMA_FIELDS if k in stored})
    if bad:
        raise ValueError(f"{where} holds a non-finite CMA-ES state ({bad}); start again with another --out")
    cma = serialization.from_state_dict(cma_template, stored)
    try:
        state = SearchState.from_history(history, cma)
    except ValueError as e:
        raise ValueError(f"{where} is corrupt: {e}") from e
    for name, cand in [("best", state.best), ("best_feasible", state.best_feasible),
                       *((f"candidate {i}", c) for i, c in enumerate(state.candidates))]:
        if cand is not None and not (np.all(np.isfinite(np.asarray(cand.x, np.float64)))
                                     and np.all(np.isfinite(np.asarray(cand.c, np.float64)))):
            raise ValueError(f"{where} holds a non-finite solution ({name}); start again with another --out")
    found = state.settings
    if comparable(found) != comparable(settings):
        diff = sorted(k for k in set(found) | set(settings) if comparable(found).get(k) != comparable(settings).get(k))
        raise ValueError(f"--resume: the checkpoint in {str(directory)!r} was written with other settings ({diff}); "
                         "use the same flags or another --out")
    if state.generations_done != int(cma.generation_counter):
        raise ValueError(f"--resume: the checkpoint in {str(directory)!r} is inconsistent (history and state differ)")
    return dataclasses.replace(state, settings=settings)
