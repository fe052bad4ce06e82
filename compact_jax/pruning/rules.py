"""Dependency rules, one per JAX primitive (DepGraph, Fang et al., CVPR 2023, Sec. 3.2 and Tab. 1).

Each rule gets the ``Context`` of the walk, the equation and the node arrays (``Dims``) of its operands, adds
ties / fixed marks / products / FLOP terms to the graph and returns the ``Dims`` of its results (an output axis
may *alias* an operand axis: same nodes, the cheapest identity tie).

- Contractions (``dot_general``, ``conv_general_dilated``) tie each contracted axis of one operand to the other's
  and each free axis to the output: a layer separates its input group from its output group. Convolution windows
  (spatial axes) are fixed.
- Element-wise ops and activations tie equal-sized axes of operands and result; a size-1 axis broadcast against a
  longer one ties nothing. Comparisons and ``select_n`` are element-wise too (``jnp.where``, ELU, ``min``/``max`` of
  two branches).
- Reductions (``reduce_sum``, ``reduce_max``, ...) drop the reduced axes: removing a unit removes one term (a
  LayerNorm's mean and variance over its units couple nothing). Pooling (``reduce_window_*``) keeps channels and
  fixes its windows. ``argmax``/``argmin``, ``sort``, ``top_k``,
  ``iota`` and dynamic slices fix the axes whose *positions* carry meaning.
- Structure: ``broadcast_in_dim``, ``reshape`` (products: the stride map), ``squeeze``, ``transpose``,
  ``concatenate`` (offsets), ``pad``, ``slice`` and ``split`` (offsets and strides), ``rev``; ``gather`` and
  ``scatter`` pass axes taken whole and fix indexed ones (elite selection in a planner).
- Calls (``jit``, ``custom_jvp_call``, ``custom_vjp_call``, ``closed_call``, ``remat``) and ``scan`` recurse into
  their jaxprs, instantiated afresh at every call site; a scan ties its carry in to its carry out.
- Random-number primitives only see keys and data: they fix everything they touch.

A primitive without a rule raises ``NotImplementedError`` naming it: guessing could silently couple or split a
group. Static slice bounds are taken as they are in the dense model: a compacted model stays consistent only where
the function derives such bounds from shapes (as ``concatenate`` and flattening reshapes do by construction).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np
from jax.extend import core

from compact_jax.pruning.graph import DimGraph, Dims


class Context(Protocol):
    graph: DimGraph
    multiplier: int
    time: int

    def call(self, jaxpr: core.Jaxpr, ins: list[Dims], multiplier: int = 1) -> list[Dims]: ...

    def cost(self, coeff: int, axes: tuple[np.ndarray, ...]) -> None: ...


Rule = Callable[[Context, core.JaxprEqn, list[Dims]], list[Dims]]


def _shape(v) -> tuple[int, ...]:
    return tuple(int(n) for n in getattr(v.aval, "shape", ()))


def _axes(axes, ndim: int) -> tuple[int, ...]:
    return tuple(a % ndim for a in axes)


# -- element-wise ---------------------------------------------------------------------------------------------------
def _elementwise(flops: int) -> Rule:
    def rule(ctx, eqn, ins):
        out_shape = _shape(eqn.outvars[0])
        out = next((d for v, d in zip(eqn.invars, ins) if _shape(v) == out_shape), None)
        if out is None:
            out = ctx.graph.value(out_shape)
        for v, dims in zip(eqn.invars, ins):
            if dims is out or len(dims) != len(out_shape):
                continue  # the aliased operand, or a scalar
            for ax, ax_out in zip(dims, out):
                if ax.size == ax_out.size:
                    ctx.graph.tie(ax, ax_out)
        ctx.cost(flops, out)
        return [out] * len(eqn.outvars)

    return rule


def _opaque(ctx, eqn, ins):
    """Keys and random bits: nothing here may be pruned."""
    for dims in ins:
        ctx.graph.fix_value(dims)
    outs = [ctx.graph.value(_shape(v)) for v in eqn.outvars]
    for dims in outs:
        ctx.graph.fix_value(dims)
    return outs


# -- contractions ---------------------------------------------------------------------------------------------------
def _dot_general(ctx, eqn, ins):
    (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
    lhs, rhs = ins
    g = ctx.graph
    out = g.value(_shape(eqn.outvars[0]))
    for a, b in zip(lc, rc):
        g.tie(lhs[a], rhs[b])
    for k, (a, b) in enumerate(zip(lb, rb)):
        g.tie(lhs[a], out[k])
        g.tie(rhs[b], out[k])
    l_free = [a for a in range(len(lhs)) if a not in lc and a not in lb]
    r_free = [b for b in range(len(rhs)) if b not in rc and b not in rb]
    free = [lhs[a] for a in l_free] + [rhs[b] for b in r_free]
    for ax, ax_out in zip(free, out[len(lb):]):
        g.tie(ax, ax_out)
        g.mark_producer(ax, ctx.time)
    ctx.cost(2, tuple(lhs) + tuple(rhs[b] for b in r_free))
    return [out]


def _conv(ctx, eqn, ins):
    p = eqn.params
    dn = p["dimension_numbers"]
    lhs_spec, rhs_spec, out_spec = dn.lhs_spec, dn.rhs_spec, dn.out_spec
    lhs, rhs = ins
    g = ctx.graph
    out = g.value(_shape(eqn.outvars[0]))
    batch = (lhs[lhs_spec[0]], out[out_spec[0]])
    features = (lhs[lhs_spec[1]], rhs[rhs_spec[1]], rhs[rhs_spec[0]], out[out_spec[1]])
    if p["batch_group_count"] == 1:
        g.tie(*batch)
    else:
        g.fix(*batch)
    if p["feature_group_count"] == 1 and p["batch_group_count"] == 1:
        g.tie(features[0], features[1])
        g.tie(features[2], features[3])
        g.mark_producer(features[2], ctx.time)
    else:  # grouped convolution: channels are not separable slices
        g.fix(*features)
    spatial = [lhs[a] for a in lhs_spec[2:]] + [rhs[a] for a in rhs_spec[2:]] + [out[a] for a in out_spec[2:]]
    g.fix(*spatial)
    ctx.cost(2, tuple(out) + tuple(rhs[a] for a in rhs_spec[2:]) + (rhs[rhs_spec[1]],))
    return [out]


# -- reductions and positional ops ------------------------------------------------------------------------------------
def _reduce(ctx, eqn, ins):
    (x,) = ins
    axes = _axes(eqn.params["axes"], len(x))
    ctx.cost(1, x)
    return [tuple(ax for i, ax in enumerate(x) if i not in axes)]


def _reduce_window(ctx, eqn, ins):
    """Pooling: axes the window leaves alone (size 1, stride 1, no padding or dilation) pass through; pooled
    (spatial) axes are windows, fixed like a convolution's."""
    (x,) = ins
    p = eqn.params
    shape = _shape(eqn.outvars[0])
    out = []
    for a, ax in enumerate(x):
        untouched = (p["window_dimensions"][a], p["window_strides"][a], tuple(p["padding"][a]),
                     p["base_dilation"][a], p["window_dilation"][a]) == (1, 1, (0, 0), 1, 1)
        if untouched:
            out.append(ax)
        else:
            out.append(ctx.graph.axis(shape[a]))
            ctx.graph.fix(ax, out[-1])
    ctx.cost(int(np.prod(p["window_dimensions"])), tuple(out))
    return [tuple(out)]


def _arg_reduce(ctx, eqn, ins):
    (x,) = ins
    axes = _axes(eqn.params["axes"], len(x))
    ctx.graph.fix(*(x[a] for a in axes))
    ctx.cost(1, x)
    return [tuple(ax for i, ax in enumerate(x) if i not in axes)]


def _cumulative(ctx, eqn, ins):
    ctx.cost(1, ins[0])
    return [ins[0]]


def _iota(ctx, eqn, ins):
    out = ctx.graph.value(_shape(eqn.outvars[0]))
    ctx.graph.fix(out[eqn.params["dimension"]])
    return [out]


def _sort(ctx, eqn, ins):
    d = eqn.params["dimension"] % len(ins[0])
    g = ctx.graph
    out = list(ins[0])
    out[d] = g.axis(ins[0][d].size)
    for dims in ins:
        g.fix(dims[d])
        for i, ax in enumerate(dims):
            if i != d:
                g.tie(ax, out[i])
    g.fix(out[d])
    return [tuple(out)] * len(eqn.outvars)


def _top_k(ctx, eqn, ins):
    (x,) = ins
    d = eqn.params.get("axis", len(x) - 1) % len(x)
    out = list(x)
    out[d] = ctx.graph.axis(eqn.params["k"])
    ctx.graph.fix(x[d], out[d])
    return [tuple(out)] * len(eqn.outvars)


# -- structure --------------------------------------------------------------------------------------------------------
def _alias(ctx, eqn, ins):
    return [ins[0]]


def _broadcast_in_dim(ctx, eqn, ins):
    x = ins[0]
    shape = _shape(eqn.outvars[0])
    out = [None] * len(shape)
    for ax, d in zip(x, eqn.params["broadcast_dimensions"]):
        if ax.size == shape[d]:
            out[d] = ax
    return [tuple(ax if ax is not None else ctx.graph.axis(n) for ax, n in zip(out, shape))]


def _reshape(ctx, eqn, ins):
    """Split both shapes into blocks of equal size; a block of one axis on each side is the identity, any other
    block is a product (its flat index is the row-major tuple of its axes)."""
    if eqn.params.get("dimensions") is not None:
        raise NotImplementedError("no pruning rule for primitive 'reshape' with a 'dimensions' permutation")
    g = ctx.graph
    x = ins[0]
    in_shape, out_shape = _shape(eqn.invars[0]), _shape(eqn.outvars[0])
    out: list[np.ndarray | None] = [None] * len(out_shape)
    a = [i for i, n in enumerate(in_shape) if n != 1]
    b = [j for j, n in enumerate(out_shape) if n != 1]
    ia = ib = 0
    while ia < len(a):
        ga, gb = [a[ia]], [b[ib]]
        pa, pb = in_shape[a[ia]], out_shape[b[ib]]
        ia, ib = ia + 1, ib + 1
        while pa != pb:
            if pa < pb:
                ga.append(a[ia])
                pa *= in_shape[a[ia]]
                ia += 1
            else:
                gb.append(b[ib])
                pb *= out_shape[b[ib]]
                ib += 1
        if len(ga) == 1 and len(gb) == 1:
            out[gb[0]] = x[ga[0]]
            continue
        for j in gb:
            out[j] = g.axis(out_shape[j])
        in_factors, out_factors = tuple(x[i] for i in ga), tuple(out[j] for j in gb)
        if len(gb) == 1:
            g.product(out_factors[0], in_factors)
        elif len(ga) == 1:
            g.product(in_factors[0], out_factors)
        else:
            flat = g.axis(pa)
            g.product(flat, in_factors)
            g.product(flat, out_factors)
    return [tuple(ax if ax is not None else g.axis(1) for ax in out)]


def _squeeze(ctx, eqn, ins):
    x = ins[0]
    dims = _axes(eqn.params["dimensions"], len(x))
    return [tuple(ax for i, ax in enumerate(x) if i not in dims)]


def _transpose(ctx, eqn, ins):
    return [tuple(ins[0][p] for p in eqn.params["permutation"])]


def _concatenate(ctx, eqn, ins):
    d = eqn.params["dimension"]
    g = ctx.graph
    out = list(ins[0])
    out[d] = g.axis(_shape(eqn.outvars[0])[d])
    offset = 0
    for k, dims in enumerate(ins):
        n = dims[d].size
        g.tie(dims[d], out[d][offset : offset + n])
        offset += n
        if k:
            for i, ax in enumerate(dims):
                if i != d:
                    g.tie(ax, out[i])
    return [tuple(out)]


def _offset_axis(g: DimGraph, src: np.ndarray, positions: np.ndarray, size: int) -> np.ndarray:
    """A fresh axis of ``size`` whose index ``positions[k]`` is tied to ``src[k]`` (positions outside are free)."""
    out = g.axis(size)
    valid = (positions >= 0) & (positions < size)
    g.tie(src[valid], out[positions[valid]])
    return out


def _pad(ctx, eqn, ins):
    x = ins[0]
    shape = _shape(eqn.outvars[0])
    out = []
    for ax, n, (lo, hi, interior) in zip(x, shape, eqn.params["padding_config"]):
        if (lo, hi, interior) == (0, 0, 0):
            out.append(ax)
        else:
            out.append(_offset_axis(ctx.graph, ax, int(lo) + np.arange(ax.size) * (int(interior) + 1), n))
    return [tuple(out)]


def _slice(ctx, eqn, ins):
    x = ins[0]
    p = eqn.params
    strides = p["strides"] or (1,) * len(x)
    out = []
    for ax, start, limit, stride in zip(x, p["start_indices"], p["limit_indices"], strides):
        if start == 0 and limit == ax.size and stride == 1:
            out.append(ax)
        else:
            picked = ax[start:limit:stride]
            fresh = ctx.graph.axis(picked.size)
            ctx.graph.tie(picked, fresh)
            out.append(fresh)
    return [tuple(out)]


def _split(ctx, eqn, ins):
    x = ins[0]
    d = eqn.params["axis"] % len(x)
    outs, offset = [], 0
    for n in eqn.params["sizes"]:
        fresh = ctx.graph.axis(int(n))
        ctx.graph.tie(x[d][offset : offset + int(n)], fresh)
        offset += int(n)
        outs.append(tuple(fresh if i == d else ax for i, ax in enumerate(x)))
    return outs


def _dynamic_slice(ctx, eqn, ins):
    x = ins[0]
    out = []
    for ax, n in zip(x, eqn.params["slice_sizes"]):
        if n == ax.size:
            out.append(ax)
        else:  # unknown offset
            fresh = ctx.graph.axis(int(n))
            ctx.graph.fix(ax, fresh)
            out.append(fresh)
    return [tuple(out)]


def _dynamic_update_slice(ctx, eqn, ins):
    x, update = ins[0], ins[1]
    for ax, ax_u in zip(x, update):
        if ax.size == ax_u.size:
            ctx.graph.tie(ax, ax_u)
        else:
            ctx.graph.fix(ax, ax_u)
    return [x]


def _rev(ctx, eqn, ins):
    x = ins[0]
    dims = _axes(eqn.params["dimensions"], len(x))
    return [tuple(ax[::-1] if i in dims else ax for i, ax in enumerate(x))]


def _gather(ctx, eqn, ins):
    """``x[idx]``-style gathers: operand axes taken whole pass through to the output; indexed, collapsed and cut
    axes are positional (fixed); the index array's batch axes become the output's batch axes."""
    operand, indices = ins[0], ins[1]
    dn = eqn.params["dimension_numbers"]
    g = ctx.graph
    shape = _shape(eqn.outvars[0])
    positional = set(dn.start_index_map) | set(dn.collapsed_slice_dims) | set(dn.operand_batching_dims)
    windows = [a for a in range(len(operand)) if a not in dn.collapsed_slice_dims and a not in dn.operand_batching_dims]
    out: list[np.ndarray | None] = [None] * len(shape)
    for a in range(len(operand)):
        whole = a not in positional and eqn.params["slice_sizes"][a] == operand[a].size
        if not whole:
            g.fix(operand[a])
        if a in windows:
            d = dn.offset_dims[windows.index(a)]
            if whole:
                out[d] = operand[a]
            else:
                out[d] = g.axis(shape[d])
                g.fix(out[d])
    batch = [d for d in range(len(shape)) if d not in dn.offset_dims]
    for ax, d in zip(indices[:-1], batch):
        out[d] = ax
    g.fix(indices[-1])
    return [tuple(out)]


def _scatter(flops: int) -> Rule:
    """``x.at[idx].set(y)`` and friends: update axes written whole tie to the operand's; indexed, inserted and cut
    axes are positional (fixed). ``flops`` per update element (1 for scatter-add and the like)."""

    def rule(ctx, eqn, ins):
        operand, indices, updates = ins[0], ins[1], ins[2]
        dn = eqn.params["dimension_numbers"]
        g = ctx.graph
        positional = set(dn.scatter_dims_to_operand_dims) | set(dn.inserted_window_dims) | set(dn.operand_batching_dims)
        windows = [
            a for a in range(len(operand)) if a not in dn.inserted_window_dims and a not in dn.operand_batching_dims
        ]
        for a, d in zip(windows, dn.update_window_dims):
            if a not in positional and updates[d].size == operand[a].size:
                g.tie(updates[d], operand[a])
            else:
                g.fix(updates[d], operand[a])
        g.fix(*(updates[d] for d in range(len(updates)) if d not in dn.update_window_dims))
        g.fix(*(operand[a] for a in positional), *indices)
        ctx.cost(flops, updates)
        return [operand]

    return rule


# -- calls and loops --------------------------------------------------------------------------------------------------
def _open(sub) -> core.Jaxpr:
    return sub.jaxpr if isinstance(sub, core.ClosedJaxpr) else sub


def _call(ctx, eqn, ins):
    return ctx.call(_open(eqn.params.get("jaxpr", eqn.params.get("call_jaxpr"))), ins)


def _scan(ctx, eqn, ins):
    p = eqn.params
    jaxpr = _open(p["jaxpr"])
    n_consts, n_carry, length = p["num_consts"], p["num_carry"], int(p["length"])
    init = ins[n_consts : n_consts + n_carry]
    x_slices = [dims[1:] for dims in ins[n_consts + n_carry :]]
    body_out = ctx.call(jaxpr, ins[:n_consts] + init + x_slices, multiplier=length)
    for dims_in, dims_out in zip(init, body_out[:n_carry]):
        for ax_in, ax_out in zip(dims_in, dims_out):
            ctx.graph.tie(ax_in, ax_out)
    ys = [(ctx.graph.axis(length), *dims) for dims in body_out[n_carry:]]
    return list(init) + ys


# -- the table --------------------------------------------------------------------------------------------------------
_ARITHMETIC = (
    "add", "add_any", "sub", "mul", "div", "rem", "pow", "max", "min", "atan2", "nextafter", "neg", "sign", "abs",
    "floor", "ceil", "round", "exp", "exp2", "log", "log1p", "expm1", "tanh", "logistic", "sin", "cos", "tan",
    "asin", "acos", "atan", "sinh", "cosh", "asinh", "acosh", "atanh", "sqrt", "rsqrt", "cbrt", "square",
    "integer_pow", "erf", "erfc", "erf_inv", "lgamma", "digamma", "is_finite", "eq", "ne", "gt", "lt", "ge", "le",
    "and", "or", "xor", "not", "select_n", "clamp", "shift_left", "shift_right_logical", "shift_right_arithmetic",
    "population_count",
)
_DATA_MOVEMENT = ("convert_element_type", "copy", "copy_p", "stop_gradient", "reduce_precision", "optimization_barrier")
_CALLS = ("jit", "pjit", "closed_call", "core_call", "custom_jvp_call", "custom_vjp_call", "remat2", "checkpoint")
_RANDOM = (
    "random_seed", "random_bits", "random_wrap", "random_unwrap", "random_fold_in", "random_split", "threefry2x32",
)

RULES: dict[str, Rule] = {
    **{name: _elementwise(1) for name in _ARITHMETIC},
    **{name: _elementwise(0) for name in _DATA_MOVEMENT},
    **{name: _call for name in _CALLS},
    **{name: _opaque for name in _RANDOM},
    "bitcast_convert_type": _elementwise(0),
    "dot_general": _dot_general,
    "conv_general_dilated": _conv,
    "reduce_sum": _reduce,
    "reduce_max": _reduce,
    "reduce_min": _reduce,
    "reduce_prod": _reduce,
    "reduce_and": _reduce,
    "reduce_or": _reduce,
    "reduce_xor": _reduce,
    "reduce_window_sum": _reduce_window,
    "reduce_window_max": _reduce_window,
    "reduce_window_min": _reduce_window,
    "argmax": _arg_reduce,
    "argmin": _arg_reduce,
    "cumsum": _cumulative,
    "cumprod": _cumulative,
    "cummax": _cumulative,
    "cummin": _cumulative,
    "cumlogsumexp": _cumulative,
    "iota": _iota,
    "sort": _sort,
    "top_k": _top_k,
    "broadcast_in_dim": _broadcast_in_dim,
    "reshape": _reshape,
    "squeeze": _squeeze,
    "transpose": _transpose,
    "concatenate": _concatenate,
    "pad": _pad,
    "slice": _slice,
    "split": _split,
    "dynamic_slice": _dynamic_slice,
    "dynamic_update_slice": _dynamic_update_slice,
    "rev": _rev,
    "gather": _gather,
    "scatter": _scatter(0),
    "scatter-add": _scatter(1),
    "scatter-mul": _scatter(1),
    "scatter-min": _scatter(1),
    "scatter-max": _scatter(1),
    "scan": _scan,
}


def rule_for(name: str) -> Rule:
    """The rule of primitive ``name``; ``NotImplementedError`` naming it when there is none."""
    try:
        return RULES[name]
    except KeyError:
        raise NotImplementedError(f"no pruning rule for primitive '{name}'") from None

