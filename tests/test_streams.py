"""The random streams a run draws never share a start (``compact_jax.streams``)."""

import jax
import numpy as np
import pytest

from compact_jax.search.calibration import calibration_keys
from compact_jax.streams import STREAMS, episode_keys, stream_hash, stream_key
from experiments.train_lyapunov import calibration_keys as v_calibration_keys


def _data(keys) -> set[tuple[int, int]]:
    keys = jax.random.key_data(keys) if jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key) else keys
    return {tuple(int(x) for x in row) for row in np.asarray(keys).reshape(-1, 2)}


def _with_resets(keys) -> set[tuple[int, int]]:
    """The episode keys and the keys their starts are drawn from (``split(key)[0]``, as ``env.reset`` and
    ``verdict_starts`` take them) and their controllers' (``split(key)[1]``)."""
    halves = jax.vmap(jax.random.split)(keys)
    return _data(keys) | _data(halves[:, 0]) | _data(halves[:, 1])


@pytest.mark.parametrize("seed", [0, 1, 7, 2**31 - 1])
def test_calibration_v_training_search_verification_confirmation_and_curve_never_share_a_start(seed):
    n = 512
    drawn = {
        "agent calibration": _with_resets(calibration_keys(seed, 64)),
        "V training": _data(jax.random.split(stream_key(seed, "v_training"))) | _data(stream_key(seed, "v_init")[None]),
        "V counterexamples": _data(jax.vmap(lambda r: jax.random.fold_in(stream_key(seed, "v_counterexamples"), r))(
            np.arange(4))),
        "V calibration": _with_resets(v_calibration_keys(seed, n)),
        "CMA-ES": _data(stream_key(seed, "cmaes")[None]),
        "search": _with_resets(episode_keys(seed, "search", 64)),
        "selection": _with_resets(episode_keys(seed, "selection", n)),
        "verification": _with_resets(episode_keys(seed, "verification", n)),
        **{f"confirmation/{i}": _with_resets(episode_keys(seed, "confirmation", n, i)) for i in range(3)},
        "curve": _with_resets(episode_keys(seed, "curve", 100)),
        "margin": _with_resets(episode_keys(seed, "margin", 40)),
        "sweep": _with_resets(episode_keys(seed, "sweep", 100)),
        "validation": _with_resets(episode_keys(seed, "validation", n)),
    }
    seen: dict[tuple[int, int], str] = {}
    for name, keys in drawn.items():
        for k in keys:
            assert k not in seen, f"{name} shares a key with {seen[k]}"
            seen[k] = name


def test_streams_are_named_and_their_hashes_distinct():
    names = [*STREAMS, *(f"confirmation/{i}" for i in range(8)), *(f"finetune_collection/{i}" for i in range(64))]
    hashes = [stream_hash(n) for n in names]
    assert len(set(hashes)) == len(hashes) and all(0 <= h < 2**31 for h in hashes)
    with pytest.raises(ValueError, match="unknown stream"):
        stream_hash("verificaton")
    # a longer draw of a stream extends the shorter one: more episodes never replace the ones already used
    assert _data(episode_keys(0, "verification", 20)) <= _data(episode_keys(0, "verification", 200))
