"""Coefficients, masks, importance and exact sparsity (compact_jax.pruning)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pruning_models as pm
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from compact_jax.pruning import (
    coefficients_for_sparsity,
    compact,
    find_groups,
    kept_units,
    make_masks,
    rank,
    removed_params,
    sparsity,
    unit_masks,
    unit_scores,
)


@pytest.fixture(scope="module")
def told():
    """The toy TOLD and its 13 groups."""
    model, fn, inputs = pm.build("toy_told")
    params = pm.init("toy_told")
    return fn, params, inputs, find_groups(fn, params, *inputs)


def _count(tree) -> int:
    return sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(tree))


def test_masks_are_shaped_like_the_params_and_zero_exactly_the_removed_units(told):
    _, params, _, groups = told
    c = np.zeros(len(groups), np.float32)
    i = groups.index("pi/Dense_0")
    c[i] = 0.5  # 4 of 8 units
    masks = make_masks(groups, params, c)
    assert jax.tree.structure(masks) == jax.tree.structure(params)
    for m, p in zip(jax.tree.leaves(masks), jax.tree.leaves(params)):
        assert m.shape == p.shape and m.dtype == p.dtype
    removed = np.setdiff1d(np.arange(8), kept_units(groups, c)[i])
    assert removed.size == 4 and set(np.asarray(groups[i].rank)[removed]) == {0, 1, 2, 3}
    m = masks["params"]["pi"]
    assert np.all(np.asarray(m["Dense_0"]["kernel"])[:, removed] == 0)
    assert np.all(np.asarray(m["Dense_0"]["bias"])[removed] == 0)
    assert np.all(np.asarray(m["Dense_1"]["kernel"])[removed, :] == 0)
    assert float(sum(x.sum() for x in jax.tree.leaves(masks))) == _count(params) - int(removed_params(groups, c))
    # the same units as activation masks (unit u of "pi/Dense_0" is that layer's output feature u)
    units = jax.jit(unit_masks)(groups, c)[i]
    np.testing.assert_array_equal(np.asarray(units), np.asarray(m["Dense_0"]["bias"]) != 0)


def test_no_coefficient_keeps_everything_and_one_unit_always_stays(told):
    _, params, _, groups = told
    ones = make_masks(groups, params, np.zeros(len(groups)))
    assert all(bool(jnp.all(m == 1)) for m in jax.tree.leaves(ones))
    kept = kept_units(groups, np.ones(len(groups)))
    assert [k.size for k in kept] == [1] * len(groups)


def test_units_go_least_important_first():
    """Unit k of a hidden layer carries weights of size k: L2 and L1 remove unit 0 first, Taylor follows grads."""
    model, fn, inputs = pm.build("concat")
    params = pm.init("concat")
    scale = jnp.arange(1.0, 6.0)
    params["params"]["a"]["kernel"] = jnp.ones((5, 5)) * scale
    params["params"]["a"]["bias"] = scale
    params["params"]["out"]["kernel"] = params["params"]["out"]["kernel"].at[:5].set(scale[:, None])
    groups = find_groups(fn, params, *inputs)
    assert groups["a"].rank == (0, 1, 2, 3, 4)
    assert rank(groups, params, "l1")["a"].rank == (0, 1, 2, 3, 4)
    expected_l2 = np.sqrt(scale**2 * (5 + 1 + 3))
    np.testing.assert_allclose(unit_scores(groups, params)[groups.index("a")], expected_l2, rtol=1e-6)
    # Taylor: |w · g| with gradients that reverse the order
    grads = jax.tree.map(jnp.ones_like, params)
    grads["params"]["a"]["kernel"] = jnp.ones((5, 5)) / scale**2
    grads["params"]["a"]["bias"] = 1 / scale**2
    grads["params"]["out"]["kernel"] = grads["params"]["out"]["kernel"].at[:5].set(1 / scale[:, None] ** 2)
    assert rank(groups, params, "taylor", grads)["a"].rank == (4, 3, 2, 1, 0)
    with pytest.raises(ValueError, match="needs grads"):
        rank(groups, params, "taylor")
    with pytest.raises(ValueError, match="unknown importance method 'l3'"):
        rank(groups, params, "l3")


def test_a_new_traced_c_never_recompiles_and_masks_vmap_over_a_population(told):
    _, params, _, groups = told
    traces = []

    @jax.jit
    def masked_sum(c):
        traces.append(1)
        masks = make_masks(groups, params, c)
        return sum(jnp.sum(m * p) for m, p in zip(jax.tree.leaves(masks), jax.tree.leaves(params))), sparsity(
            groups, params, c
        )

    rng = np.random.default_rng(0)
    population = rng.uniform(0, 1, (4, len(groups))).astype(np.float32)
    results = [masked_sum(c) for c in population]
    assert len(traces) == 1
    batched = jax.jit(jax.vmap(lambda c: make_masks(groups, params, c)))(population)
    for k, c in enumerate(population):
        single = make_masks(groups, params, c)
        assert all(bool(jnp.array_equal(b[k], s)) for b, s in zip(jax.tree.leaves(batched), jax.tree.leaves(single)))
        assert float(results[k][1]) == pytest.approx(float(sparsity(groups, params, c)), abs=1e-7)
    # the group set is a static pytree: it can be a jit argument too
    jit_masks = jax.jit(make_masks)(groups, params, population[0])
    assert all(bool(jnp.array_equal(a, b)) for a, b in zip(jax.tree.leaves(jit_masks),
                                                          jax.tree.leaves(make_masks(groups, params, population[0]))))


@settings(max_examples=10, deadline=None)
@given(st.data())
def test_sparsity_is_exactly_what_compaction_removes(told, data):
    _, params, _, groups = told
    c = np.array(data.draw(st.lists(st.floats(0, 1), min_size=len(groups), max_size=len(groups))), np.float32)
    small, _ = compact(groups, params, c)
    n_dense, n_small = _count(params), _count(small)
    assert int(removed_params(groups, c)) == n_dense - n_small
    assert int(_jit_removed(groups, c)) == n_dense - n_small  # traced c: the same count
    assert float(sparsity(groups, params, c)) == pytest.approx(1 - n_small / n_dense, abs=1e-7)


_jit_removed = jax.jit(removed_params)


@pytest.mark.parametrize(
    "c, match",
    [
        (np.zeros(3), r"c must have shape \(13,\), one coefficient per group \['encoder/Conv_0'"),
        (np.r_[np.zeros(12), np.nan], r"c\[12\] = nan for group 'q2/Dense_1' must be a number in \[0, 1\]"),
        (np.r_[1.5, np.zeros(12)], r"c\[0\] = 1.5 for group 'encoder/Conv_0' must be a number in \[0, 1\]"),
        (np.r_[np.zeros(5), -0.1, np.zeros(7)], r"c\[5\] = -0.1 for group 'reward/Dense_0' must be a number"),
    ],
)
def test_bad_coefficients_raise_naming_the_group(told, c, match):
    _, params, _, groups = told
    for call in (make_masks, sparsity, compact):
        with pytest.raises(ValueError, match=match):
            call(groups, params, c)


def test_params_that_do_not_match_the_groups_are_rejected(told):
    _, params, _, groups = told
    small, _ = compact(groups, params, np.full(len(groups), 0.5))
    with pytest.raises(ValueError, match="parameter 'dynamics/Dense_0/bias' has shape"):
        make_masks(groups, small, np.zeros(len(groups)))
    with pytest.raises(ValueError, match="do not match the groups' parameter tree"):
        sparsity(groups, {"params": {"pi": params["params"]["pi"]}}, np.zeros(len(groups)))


def test_coefficients_for_sparsity_reach_the_target_with_the_smallest_uniform_c():
    from compact_jax.tdmpc.config import TDMPCConfig
    from compact_jax.tdmpc.model import TOLD, abstract_params

    from compact_jax.search.closed_loop import told_closed_loop_fn, told_example_inputs

    cfg = TDMPCConfig.default().model
    params = pm.random_params(abstract_params(cfg), 0)
    groups = find_groups(told_closed_loop_fn(TOLD(cfg)), params, *told_example_inputs(cfg))
    specific = lambda g: g.kind == "component"  # noqa: E731 (COM-PACT leaves coupling groups at c = 0)
    c = coefficients_for_sparsity(0.10, groups, specific)
    s = float(sparsity(groups, params, c))
    assert 0.10 <= s < 0.11  # COM-PACT's Experiment I asks for [10 %, 11 %]
    u = c[groups.index("pi/Dense_1")]
    assert c[groups.index("encoder/Dense_0+dynamics/Dense_2")] == 0 and np.all(c[c > 0] == u)
    # the previous step (the largest k/n below u) misses the target
    steps = np.unique([k / g.n_units for g in groups if specific(g) for k in range(g.n_units)])
    below = np.where(c > 0, steps[steps < u - 1e-7].max(), 0).astype(np.float32)
    assert float(sparsity(groups, params, below)) < 0.10
    c_heads = coefficients_for_sparsity(0.05, groups, ["q1/Dense_1", "q2/Dense_1"])
    assert np.count_nonzero(c_heads) == 2
    with pytest.raises(ValueError, match="out of reach"):
        coefficients_for_sparsity(0.5, groups, ["q1/Dense_1"])
    with pytest.raises(ValueError, match=r"target sparsity must be in \[0, 1\)"):
        coefficients_for_sparsity(1.0, groups)


def test_round_kept_units_keeps_a_multiple_rounding_up_on_matching_groups_only(told):
    from compact_jax.pruning import round_kept_units

    _, params, _, groups = told
    rng = np.random.default_rng(0)
    c = rng.uniform(0.1, 0.9, len(groups)).astype(np.float32)
    chosen = [i for i, g in enumerate(groups) if g.name.startswith(("pi/", "q1/"))]
    assert len(chosen) == 4, groups.names
    rounded = round_kept_units(groups, c, 3, ("pi/*", "q1/*"))
    before, after = kept_units(groups, c), kept_units(groups, rounded)
    assert any(len(before[i]) % 3 for i in chosen)  # the case is not trivial
    for i, g in enumerate(groups):
        if i in chosen:
            assert len(after[i]) % 3 == 0 or len(after[i]) == g.n_units
            assert len(before[i]) <= len(after[i]) < len(before[i]) + 3
            assert set(before[i]) <= set(after[i])  # rounding only brings units back
        else:
            assert rounded[i] == c[i]
    assert sparsity(groups, params, rounded) <= sparsity(groups, params, c)
    with pytest.raises(ValueError, match="no group matches"):
        round_kept_units(groups, c, 4, ("nothing*",))
    with pytest.raises(ValueError, match="multiple"):
        round_kept_units(groups, c, 0)


def test_round_kept_units_nearest_rounds_each_kept_count_to_the_closest_multiple(told):
    from compact_jax.pruning import round_kept_units

    _, params, _, groups = told
    c = np.random.default_rng(1).uniform(0.1, 0.9, len(groups)).astype(np.float32)
    before = kept_units(groups, c)
    after = kept_units(groups, round_kept_units(groups, c, 4, mode="nearest"))
    assert any(len(b) % 4 for b in before)  # the case is not trivial
    for b, a, g in zip(before, after, groups):
        assert len(a) % 4 == 0 or len(a) == g.n_units
        assert abs(len(a) - len(b)) <= 2 or len(a) == min(4, g.n_units)
        assert (set(a) <= set(b)) or (set(b) <= set(a))  # the same ranking, cut at another count
    with pytest.raises(ValueError, match="mode"):
        round_kept_units(groups, c, 4, mode="down")
