"""Named random streams: every set of starts a run draws comes from its own path, so no two share one.

With JAX's Threefry keys ``split(k, n)[j] == fold_in(k, j)``: streams numbered ``fold_in(key(seed), s)`` and episode
keys ``split(stream, n)`` alias each other across levels (stream 1's episode 2 was stream 2's episode 1's parent's
sibling; the old calibration key 0 equalled the reset key of verification episode 7919). Here a stream is one
``fold_in`` of the seed's key with a 31-bit hash of its *name* (``"verification"``, ``"curve/3"``, …), and its
episodes are ``split`` of that key: every stream key sits at the same depth under a distinct constant, and every
episode key under a distinct stream key (``tests/test_streams.py`` checks that the streams a run draws never share a
start). ``STREAMS`` lists the names in use; a name outside it is refused, so a typo cannot silently share a stream.
"""

from __future__ import annotations

import zlib

import jax

STREAMS = (
    "agent_calibration",  # the dense closed loop the compensation and the importance are computed from
    "v_training", "v_init", "v_counterexamples", "v_calibration",  # experiments.train_lyapunov
    "cmaes", "search",  # the CMA-ES draws, the search's candidate starts
    "selection", "verification", "confirmation", "curve", "margin", "sweep",  # after the search
    "finetune_collection", "finetune_steps",  # search.finetune
    "validation",  # experiments.lyapunov_validate
    "evaluation",  # experiments.table3, component_sensitivity, benchmarks
    "export_closed_loop", "export_value_parity",  # experiments.export
    "robustness",  # experiments.robustness
)


def stream_hash(name: str) -> int:
    """The 31-bit constant a stream's name is folded in as (CRC-32 of ``compact_jax/<name>``)."""
    base = name.split("/")[0]
    if base not in STREAMS:
        raise ValueError(f"unknown stream {name!r}; the streams are {STREAMS}")
    return zlib.crc32(f"compact_jax/{name}".encode()) & 0x7FFFFFFF


def stream_name(name: str, index: int | None = None) -> str:
    """``name`` or ``name/index`` (the ``index``-th stream of a kind: a curve point, a confirmation attempt)."""
    if index is None:
        return name
    if isinstance(index, bool) or int(index) != index or index < 0:
        raise ValueError(f"a stream index must be an integer >= 0, got {index!r}")
    return f"{name}/{int(index)}"


def stream_key(seed: int, name: str, index: int | None = None) -> jax.Array:
    """The key of stream ``name`` (``/index``) under ``seed``: ``fold_in(key(seed), stream_hash(name))``."""
    return jax.random.fold_in(jax.random.key(seed), stream_hash(stream_name(name, index)))


def episode_keys(seed: int, name: str, episodes: int, index: int | None = None) -> jax.Array:
    """``episodes`` keys of stream ``name`` (``/index``): ``split(stream_key(...), episodes)``; a prefix of a longer
    draw of the same stream (so more episodes extend, never replace, the ones a run already used)."""
    return jax.random.split(stream_key(seed, name, index), episodes)
