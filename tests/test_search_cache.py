"""The post-search trace cache: keyed by everything a batch depends on, read back bit for bit, atomic."""

import jax
import numpy as np

from compact_jax.search.cache import TraceCache, cached, digest


def test_digest_sees_values_dtypes_shapes_keys_and_settings():
    a = {"w": np.arange(6, dtype=np.float32).reshape(2, 3)}
    assert digest(a, "x", {"k": 1}) == digest({"w": np.arange(6, dtype=np.float32).reshape(2, 3)}, "x", {"k": 1})
    changed = {"w": a["w"].copy()}
    changed["w"][1, 2] = np.nextafter(changed["w"][1, 2], np.float32(9))  # one ulp
    assert digest(changed) != digest(a)
    assert digest({"w": a["w"].astype(np.float64)}) != digest(a)
    assert digest({"w": a["w"].reshape(3, 2)}) != digest(a)
    assert digest(a, {"k": 1}) != digest(a, {"k": 2})
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    assert digest(keys) == digest(jax.random.split(jax.random.PRNGKey(0), 3)) != digest(jax.random.split(
        jax.random.PRNGKey(1), 3))
    typed = jax.random.split(jax.random.key(0), 2)  # new-style keys hash by their data
    assert digest(typed) == digest(jax.random.split(jax.random.key(0), 2))


def test_a_batch_is_computed_once_read_back_exactly_and_recomputed_when_unreadable(tmp_path):
    cache, calls = TraceCache(tmp_path / "verdicts"), []

    def compute():
        calls.append(1)
        return {"v": np.linspace(0, 1, 7, dtype=np.float32), "ok": np.array([True, False])}

    first = cached(cache, ("verdict", np.ones(3), {"hold": 10}), compute)
    again = cached(cache, ("verdict", np.ones(3), {"hold": 10}), compute)
    assert len(calls) == 1 and cache.hits == 1 and cache.misses == 1
    for k in first:
        np.testing.assert_array_equal(first[k], again[k])
        assert first[k].dtype == again[k].dtype
    cached(cache, ("verdict", np.ones(3), {"hold": 11}), compute)  # other settings: another batch
    assert len(calls) == 2
    (stored,) = [p for p in cache.root.glob("*.npz") if p.read_bytes() and p.name.startswith(
        digest("verdict", np.ones(3), {"hold": 10}))]
    stored.write_bytes(b"half-written")  # unreadable: computed again, never a crash
    cached(cache, ("verdict", np.ones(3), {"hold": 10}), compute)
    assert len(calls) == 3
    assert not list(cache.root.glob(".*.tmp"))  # every write went through a temp file and a rename
    cache.clear()
    assert not list(cache.root.glob("*.npz"))
    assert cached(None, ("x",), compute)["v"].shape == (7,) and len(calls) == 4  # no cache: just the computation
