"""Calibration statistics: what every pruned unit feeds into the layers that read it, measured on data.

Pruning a unit zeroes its weights, so its mean contribution vanishes from every layer that reads it (a *consumer*)
and every later activation shifts. Compensation (``compensation.py``) and data-driven importance
(``importance.py``) need, for each consumer, the first two moments of its input features on representative data:

    x ∈ R^d: the consumer's input features (a dense layer's input vector; a convolution's input *patch*, k·k·C
             values, the rows of its im2col matrix), one row per sample (and per output position for a conv);
    mean = E[x],   cov = E[(x − mean)(x − mean)ᵀ]

``find_consumers(fn, params, *args)`` walks the traced jaxpr of any function of a params pytree and returns every
contraction (``dot_general``, ``conv_general_dilated``) whose weights are a params leaf used as it is (a
``kernel``), with the params leaf added to its output right after (its ``bias``, if any) and the layout that maps
the kernel to a ``(d, n_out)`` matrix. ``calibrate(fn, params, *batch)`` evaluates ``fn`` on the batch (in chunks,
jitted) with an interpreter that records those moments at every such contraction — a kernel used at several call
sites (a dynamics model applied twice) pools all of them. Nothing here knows the model: any Flax ``Dense`` /
``Conv`` (or hand-written ``x @ W + b``) reached through ``jit``, ``custom_jvp``/``custom_vjp``, ``remat`` and
``scan`` (unrolled) is found. Contractions inside ``while``/``cond`` are evaluated but not recorded.

Each chunk's moments are centred on the chunk's mean (float32) and merged across chunks in float64 on the host
(Chan, Golub & LeVeque's pairwise update); they are stored in float32.
"""

from __future__ import annotations

import dataclasses
import math
from collections import defaultdict

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.extend import core

from compact_jax.pruning.paths import leaf_paths
from compact_jax.pruning.types import GroupSet

DENSE = "dense"
CONV = "conv"

_CALLS = ("jit", "pjit", "closed_call", "core_call", "custom_jvp_call", "custom_vjp_call", "remat2", "checkpoint")
_IDENTITY = ("convert_element_type", "copy", "copy_p")  # the kernel passes through unchanged
_BIAS_SHAPING = ("reshape", "broadcast_in_dim", "convert_element_type", "copy", "copy_p")


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class Consumer:
    """A contraction whose weights are the params leaf ``kernel``: ``y = x_features @ K + bias``.

    ``in_axes``: the kernel axes contracted with the input, in feature order (feature ``f`` is the row-major index
    over them); ``out_axes``: the kernel axes of the outputs. ``kind``: ``"dense"`` (``lhs_contracting``: the
    input's contracted axes, paired with ``in_axes``) or ``"conv"`` (``window_strides``, ``padding``,
    ``lhs_dilation``, ``rhs_dilation``, ``dimension_numbers`` as in the jaxpr; features are ``(C, *window)``, the
    order of ``lax.conv_general_dilated_patches``). ``bias``: the 1-D params leaf added to the output, or ``None``.
    """

    kernel: str
    kernel_shape: tuple[int, ...]
    kind: str
    in_axes: tuple[int, ...]
    out_axes: tuple[int, ...]
    bias: str | None = None
    lhs_contracting: tuple[int, ...] = ()
    window_strides: tuple[int, ...] = ()
    padding: tuple[tuple[int, int], ...] = ()
    lhs_dilation: tuple[int, ...] = ()
    rhs_dilation: tuple[int, ...] = ()
    dimension_numbers: tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]] = ((), (), ())

    @property
    def n_features(self) -> int:
        return math.prod(self.kernel_shape[a] for a in self.in_axes)

    @property
    def n_out(self) -> int:
        return math.prod(self.kernel_shape[a] for a in self.out_axes)

    def matrix(self, kernel: jax.Array) -> jax.Array:
        """The kernel as a ``(n_features, n_out)`` matrix."""
        return jnp.transpose(kernel, self.in_axes + self.out_axes).reshape(self.n_features, self.n_out)

    def unmatrix(self, matrix: jax.Array) -> jax.Array:
        """Inverse of ``matrix``: a ``(n_features, n_out)`` matrix back to the kernel's shape and layout."""
        order = self.in_axes + self.out_axes
        shaped = matrix.reshape(tuple(self.kernel_shape[a] for a in order))
        return jnp.transpose(shaped, np.argsort(order))

    def features(self, lhs: jax.Array) -> jax.Array:
        """The input's feature rows ``(rows, n_features)`` (a conv: one row per output position)."""
        if self.kind == DENSE:
            rest = [a for a in range(lhs.ndim) if a not in self.lhs_contracting]
            return jnp.transpose(lhs, rest + list(self.lhs_contracting)).reshape(-1, self.n_features)
        lhs_spec, rhs_spec, out_spec = self.dimension_numbers
        window = tuple(self.kernel_shape[a] for a in rhs_spec[2:])
        patches = jax.lax.conv_general_dilated_patches(
            lhs, window, self.window_strides, self.padding, self.lhs_dilation, self.rhs_dilation,
            jax.lax.ConvDimensionNumbers(lhs_spec, rhs_spec, out_spec), precision=jax.lax.Precision.HIGHEST)
        return jnp.moveaxis(patches, out_spec[1], -1).reshape(-1, self.n_features)

    def feature_index(self, axis: int) -> np.ndarray:
        """For each feature, its index along kernel axis ``axis`` (one of ``in_axes``)."""
        sizes = tuple(self.kernel_shape[a] for a in self.in_axes)
        return np.unravel_index(np.arange(self.n_features), sizes)[self.in_axes.index(axis)]

    def feature_keep(self, keeps: dict) -> jax.Array | np.ndarray | None:
        """Which features stay, from ``coefficients.axis_keeps``; ``None`` when no group touches the inputs."""
        keep = None
        for axis in self.in_axes:
            k = keeps.get((self.kernel, axis))
            if k is not None:
                k = k[self.feature_index(axis)]
                keep = k if keep is None else keep & k
        return keep

    def feature_units(self, groups: GroupSet, group: int) -> np.ndarray:
        """For each feature, the unit of ``groups[group]`` it belongs to, or -1."""
        units = np.full(self.n_features, -1)
        for m in groups[group].members:
            if m.path == self.kernel and m.axis in self.in_axes:
                uoi = np.asarray(m.unit_of_index)[self.feature_index(m.axis)]
                units = np.where(uoi >= 0, uoi, units)
        return units


@struct.dataclass
class Calibration:
    """Moments of every consumer's input features on a calibration batch (see the module docstring).

    ``consumers`` and ``rows`` (feature rows seen per consumer) are static; ``mean`` ``(d,)`` and ``cov``
    ``(d, d)`` per consumer are arrays, so a ``Calibration`` passes through ``jit``/``vmap`` as an argument.
    """

    consumers: tuple[Consumer, ...] = struct.field(pytree_node=False)
    rows: tuple[int, ...] = struct.field(pytree_node=False)
    mean: tuple[jax.Array, ...]
    cov: tuple[jax.Array, ...]

    def __len__(self) -> int:
        return len(self.consumers)

    def index(self, kernel: str) -> int:
        for i, cons in enumerate(self.consumers):
            if cons.kernel == kernel:
                return i
        raise KeyError(f"no calibrated consumer with kernel {kernel!r}")

    def second_moment(self, i: int) -> np.ndarray:
        """``E[x xᵀ]`` of consumer ``i`` (float64)."""
        mu = np.asarray(self.mean[i], np.float64)
        return np.asarray(self.cov[i], np.float64) + np.outer(mu, mu)


# -- the interpreter ------------------------------------------------------------------------------------------------
class _Walk:
    """Evaluates a jaxpr equation by equation, tracking which values are params leaves (``prov``), recording the
    structure (``consumers``) and, for the consumers in ``wanted``, the moments of their input features."""

    def __init__(self, paths: list[str], shapes: list[tuple[int, ...]], wanted: set[str] | None):
        self.paths, self.shapes, self.wanted = paths, shapes, wanted
        self.consumers: dict[str, Consumer] = {}
        self.features: dict[str, list] = defaultdict(list)  # kernel -> feature rows of each call site

    def run(self, jaxpr: core.Jaxpr, consts, args, prov: dict) -> list:
        env: dict = {}
        kprov: dict = {}  # var -> leaf index, for values that are a params leaf as it is
        bprov: dict = {}  # var -> leaf index, for a 1-D leaf reshaped / broadcast (a bias about to be added)
        made_by: dict = {}  # contraction output var -> kernel path

        def read(v):
            return v.val if isinstance(v, core.Literal) else env[v]

        for v, x in zip(jaxpr.constvars, consts):
            env[v] = x
        for i, (v, x) in enumerate(zip(jaxpr.invars, args)):
            env[v] = x
            if i in prov:
                kprov[v] = bprov[v] = prov[i]
        for eqn in jaxpr.eqns:
            name = eqn.primitive.name
            ins = [read(v) for v in eqn.invars]
            leaf_in = [kprov.get(v) if not isinstance(v, core.Literal) else None for v in eqn.invars]
            if name in _CALLS:
                sub = eqn.params.get("jaxpr", eqn.params.get("call_jaxpr"))
                inner, inner_consts = (sub.jaxpr, sub.consts) if isinstance(sub, core.ClosedJaxpr) else (sub, [])
                outs = self.run(inner, inner_consts, ins, {k: leaf for k, leaf in enumerate(leaf_in) if leaf is not None})
            elif name == "scan" and any(leaf is not None for leaf in leaf_in[: eqn.params["num_consts"]]):
                outs = self._scan(eqn, ins, leaf_in)
            else:
                with eqn.ctx.manager:
                    outs = eqn.primitive.bind(*ins, **eqn.primitive.get_bind_params(eqn.params))
                if not eqn.primitive.multiple_results:
                    outs = [outs]
            if name in ("dot_general", "conv_general_dilated") and leaf_in[1] is not None and leaf_in[0] is None:
                cons = self._consumer(eqn, leaf_in[1])
                if cons is not None:
                    made_by[eqn.outvars[0]] = cons.kernel
                    if self.wanted is None or cons.kernel in self.wanted:
                        self.features[cons.kernel].append(cons.features(ins[0]).astype(jnp.float32))
            elif name == "add":
                self._bias(eqn, made_by, bprov)
            if name in _IDENTITY and leaf_in[0] is not None:
                kprov[eqn.outvars[0]] = leaf_in[0]
            if name in _BIAS_SHAPING and not isinstance(eqn.invars[0], core.Literal) and eqn.invars[0] in bprov:
                bprov[eqn.outvars[0]] = bprov[eqn.invars[0]]
            env.update(zip(eqn.outvars, outs))
        return [read(v) for v in jaxpr.outvars]

    def _scan(self, eqn, ins, leaf_in) -> list:
        """A scan whose constants include a params leaf, unrolled so that its contractions are recorded."""
        p = eqn.params
        body = p["jaxpr"]
        n_consts, n_carry, length = p["num_consts"], p["num_carry"], int(p["length"])
        consts, carry, xs = ins[:n_consts], ins[n_consts: n_consts + n_carry], ins[n_consts + n_carry:]
        prov = {k: leaf for k, leaf in enumerate(leaf_in[:n_consts]) if leaf is not None}
        ys = []
        for t in (reversed(range(length)) if p["reverse"] else range(length)):
            outs = self.run(body.jaxpr, body.consts, [*consts, *carry, *(x[t] for x in xs)], prov)
            carry, y = outs[:n_carry], outs[n_carry:]
            ys.append(y)
        if p["reverse"]:
            ys.reverse()
        stacked = [jnp.stack([y[k] for y in ys]) for k in range(len(eqn.outvars) - n_carry)]
        return [*carry, *stacked]

    def _consumer(self, eqn, leaf: int) -> Consumer | None:
        path, shape = self.paths[leaf], self.shapes[leaf]
        p = eqn.params
        if eqn.primitive.name == "dot_general":
            (lc, rc), (lb, rb) = p["dimension_numbers"]
            if lb or rb:
                return None  # batched products: not a layer
            cons = Consumer(path, shape, DENSE, tuple(int(a) for a in rc),
                            tuple(a for a in range(len(shape)) if a not in rc), lhs_contracting=tuple(int(a) for a in lc))
        else:
            if p["feature_group_count"] != 1 or p["batch_group_count"] != 1:
                return None  # grouped convolutions: channels are not separable
            dn = p["dimension_numbers"]
            lhs_spec, rhs_spec, out_spec = (tuple(int(a) for a in s) for s in (dn.lhs_spec, dn.rhs_spec, dn.out_spec))
            cons = Consumer(path, shape, CONV, (rhs_spec[1], *rhs_spec[2:]), (rhs_spec[0],),
                            window_strides=tuple(p["window_strides"]),
                            padding=tuple((int(lo), int(hi)) for lo, hi in p["padding"]),
                            lhs_dilation=tuple(p["lhs_dilation"]), rhs_dilation=tuple(p["rhs_dilation"]),
                            dimension_numbers=(lhs_spec, rhs_spec, out_spec))
        known = self.consumers.get(path)
        if known is None:
            self.consumers[path] = cons
        elif dataclasses.replace(known, bias=None) != cons:
            raise NotImplementedError(f"kernel {path!r} is used by contractions of different layouts")
        return self.consumers[path]

    def _bias(self, eqn, made_by: dict, bprov: dict) -> None:
        """``add(contraction output, reshaped 1-D leaf)``: that leaf is the consumer's bias."""
        a, b = eqn.invars
        for y, other in ((a, b), (b, a)):
            if isinstance(y, core.Literal) or isinstance(other, core.Literal) or y not in made_by or other not in bprov:
                continue
            cons = self.consumers[made_by[y]]
            leaf = bprov[other]
            bshape = tuple(other.aval.shape)
            out_shape = tuple(y.aval.shape)
            axis = (cons.dimension_numbers[2][1] if cons.kind == CONV else len(out_shape) - 1)
            fits = (len(self.shapes[leaf]) == 1 and len(cons.out_axes) == 1 and self.shapes[leaf][0] == cons.n_out
                    and len(bshape) == len(out_shape) and bshape[axis] == cons.n_out
                    and all(n == 1 for k, n in enumerate(bshape) if k != axis))
            if fits and cons.bias in (None, self.paths[leaf]):
                self.consumers[cons.kernel] = dataclasses.replace(cons, bias=self.paths[leaf])


def _walk_fn(fn, params, args, wanted):
    paths = leaf_paths(params)
    leaves = jax.tree_util.tree_leaves(params)
    shapes = [tuple(int(n) for n in np.shape(x)) for x in leaves]
    closed = jax.make_jaxpr(fn)(params, *args)
    walk = _Walk(paths, shapes, wanted)
    flat_args = jax.tree_util.tree_leaves(args)
    walk.run(closed.jaxpr, closed.consts, [*leaves, *flat_args], {i: i for i in range(len(leaves))})
    return walk


def find_consumers(fn, params, *example_args, groups: GroupSet | None = None) -> tuple[Consumer, ...]:
    """Every contraction of ``fn(params, *example_args)`` whose weights are a params leaf, in first-use order.

    With ``groups``, only those whose input features some group touches (what compensation can act on).
    """
    found: dict[str, Consumer] = {}

    def structure(p, a):
        found.update(_walk_fn(fn, p, a, set()).consumers)
        return 0

    jax.eval_shape(structure, params, example_args)
    consumers = tuple(found.values())
    if groups is not None:
        touched = {(m.path, m.axis) for g in groups for m in g.members}
        consumers = tuple(c for c in consumers if any((c.kernel, a) in touched for a in c.in_axes))
    return consumers


def calibrate(fn, params, *batch, groups: GroupSet | None = None, chunk: int = 256) -> Calibration:
    """The input moments of every consumer of ``fn`` (those ``groups`` touch, if given) on ``batch``.

    ``batch``: the arguments of ``fn`` after the params, each with the samples on its leading axis (e.g.
    observations ``(N, H, W, C)``); they are fed in chunks of ``chunk`` samples (one compilation per chunk size).
    """
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    leaves = [jnp.asarray(x) for x in jax.tree_util.tree_leaves(batch)]
    if not leaves:
        raise ValueError("calibrate needs a batch of inputs")
    n = int(leaves[0].shape[0])
    if n == 0 or any(int(x.shape[0]) != n for x in leaves):
        raise ValueError(f"every batch argument needs the same number (> 0) of samples on axis 0, got "
                         f"{[tuple(x.shape) for x in leaves]}")
    consumers = find_consumers(fn, params, *jax.tree.map(lambda x: x[:1], batch), groups=groups)
    wanted = {c.kernel for c in consumers}

    @jax.jit
    def chunk_moments(p, args):
        """Per consumer: rows, their mean and centred scatter ``Σ (x − m)(x − m)ᵀ`` (centred per chunk, so the
        float32 sums lose nothing to a large mean)."""
        walk = _walk_fn(fn, p, args, wanted)
        out = {}
        for k, parts in walk.features.items():
            x = jnp.concatenate(parts) if len(parts) > 1 else parts[0]
            m = x.mean(0)
            xc = x - m
            out[k] = (x.shape[0], m, jnp.matmul(xc.T, xc, precision=jax.lax.Precision.HIGHEST))
        return out

    rows = dict.fromkeys(wanted, 0)
    mean = {c.kernel: np.zeros(c.n_features) for c in consumers}
    scatter = {c.kernel: np.zeros((c.n_features, c.n_features)) for c in consumers}
    for start in range(0, n, chunk):
        out = chunk_moments(params, jax.tree.map(lambda x: x[start: start + chunk], batch))
        for k, (r, m, sc) in out.items():  # Chan et al.'s pairwise update of mean and scatter
            r, m, sc = int(r), np.asarray(m, np.float64), np.asarray(sc, np.float64)
            total = rows[k] + r
            delta = m - mean[k]
            scatter[k] += sc + np.outer(delta, delta) * (rows[k] * r / total)
            mean[k] += delta * (r / total)
            rows[k] = total
    kept = [c for c in consumers if rows[c.kernel] > 0]
    means = [jnp.asarray(mean[c.kernel], jnp.float32) for c in kept]
    covs = []
    for c in kept:
        cov = scatter[c.kernel] / rows[c.kernel]
        covs.append(jnp.asarray(0.5 * (cov + cov.T), jnp.float32))
    return Calibration(tuple(kept), tuple(rows[c.kernel] for c in kept), tuple(means), tuple(covs))
