"""compact_jax.checkpoint: the one checkpoint folder format (named trees + JSON metadata), atomic and checked."""

import json

import numpy as np
import pytest

from compact_jax import checkpoint

KIND = "compact_jax.test"


def _tree():
    return {"a": {"w": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.zeros(3, np.float32)},
            "count": np.asarray(7, np.int32)}


def _save(path, tree=None, **extra):
    tree = _tree() if tree is None else tree
    metadata = {"format": KIND, "version": 1, "arrays": checkpoint.tree_shapes(tree), **extra}
    return checkpoint.save(path, metadata, {"state": tree})


def test_round_trip_and_atomic_replacement(tmp_path):
    path = _save(tmp_path / "ckpt", note="first")
    meta = checkpoint.read_metadata(path, KIND, 1, "test checkpoint")
    assert meta["note"] == "first" and meta["arrays"] == {"a/b": [3], "a/w": [2, 3], "count": []}
    restored = checkpoint.restore(path, "state", meta["arrays"], check_finite=True)
    for key, value in checkpoint.flat_leaves(_tree()).items():
        np.testing.assert_array_equal(checkpoint.flat_leaves(restored)[key], value)
    doubled = {"a": {"w": 2 * _tree()["a"]["w"], "b": _tree()["a"]["b"]}, "count": np.asarray(8, np.int32)}
    _save(path, doubled, note="second")  # replaces the folder whole
    assert checkpoint.read_metadata(path, KIND, 1, "test checkpoint")["note"] == "second"
    assert int(checkpoint.restore(path, "state", meta["arrays"], check_finite=True)["count"]) == 8
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt"]  # no temporary or old folder left behind
    with pytest.raises(ValueError, match="'format' and 'version'"):
        checkpoint.save(tmp_path / "bad", {"format": KIND}, {})


def test_what_a_killed_save_left_is_cleaned_or_put_back(tmp_path):
    path = _save(tmp_path / "ckpt", note="first")
    (tmp_path / ".ckpt.tmp-dead1").mkdir()  # a kill mid-write of the next checkpoint
    _save(path, note="second")
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt"]
    path.rename(tmp_path / ".ckpt.old-123")  # a kill between the two renames: only the previous one is left
    _save(tmp_path / "other")  # another folder's save touches nothing of this one
    assert (tmp_path / ".ckpt.old-123").is_dir()
    checkpoint.clean_stale(path)
    assert checkpoint.read_metadata(path, KIND, 1, "test checkpoint")["note"] == "second"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt", "other"]


def test_clear_errors_for_missing_foreign_and_mismatched_checkpoints(tmp_path):
    with pytest.raises(FileNotFoundError, match="no test checkpoint at"):
        checkpoint.read_metadata(tmp_path / "missing", KIND, 1, "test checkpoint")
    path = _save(tmp_path / "ckpt")
    with pytest.raises(ValueError, match="is not a other.kind checkpoint"):
        checkpoint.read_metadata(path, "other.kind", 1, "test checkpoint")
    with pytest.raises(ValueError, match="format version 1; this code reads 2"):
        checkpoint.read_metadata(path, KIND, 2, "test checkpoint")
    expected = checkpoint.tree_shapes(_tree())
    with pytest.raises(ValueError, match=r"shape mismatch a/w: \[2, 3\] != \[3, 3\]"):
        checkpoint.restore(path, "state", {**expected, "a/w": [3, 3]}, check_finite=False)
    with pytest.raises(ValueError, match=r"missing \['extra'\]"):
        checkpoint.restore(path, "state", {**expected, "extra": [1]}, check_finite=False)
    with pytest.raises(ValueError, match="corrupt: (cannot read )?other/"):
        checkpoint.restore(path, "other", expected, check_finite=False)
    (path / checkpoint.METADATA).write_text("{not json")
    with pytest.raises(ValueError, match="corrupt: unreadable metadata.json"):
        checkpoint.read_metadata(path, KIND, 1, "test checkpoint")


def test_non_finite_values_are_refused_on_request(tmp_path):
    tree = _tree()
    tree["a"]["b"] = np.asarray([0.0, np.nan, np.inf], np.float32)
    path = _save(tmp_path / "ckpt", tree)
    assert checkpoint.non_finite(tree) == ["a/b"]
    meta = json.loads((path / checkpoint.METADATA).read_text())
    with pytest.raises(ValueError, match=r"non-finite values in \['a/b'\]"):
        checkpoint.restore(path, "state", meta["arrays"], check_finite=True)
    restored = checkpoint.restore(path, "state", meta["arrays"], check_finite=False)
    assert np.isnan(restored["a"]["b"][1])
