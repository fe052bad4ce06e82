"""TOLD, the Task-Oriented Latent Dynamics model of TD-MPC (Hansen, Wang & Su, 2022, Sec. 3.2 and App. C).

Five learned components around a latent state ``z``:

- representation ``z = h(s)``: ``encoder`` (pixels → latent);
- latent dynamics ``z' = d(z, a)``: ``dynamics``;
- reward ``r̂ = R(z, a)``: ``reward``;
- policy ``â = π(z)``: ``pi`` (tanh-squashed);
- two state-action values ``Q1(z, a)``, ``Q2(z, a)``: ``q1``, ``q2``.

The parameter tree is Flax's ``{"params": {"encoder": ..., "dynamics": ..., "reward": ..., "pi": ..., "q1": ...,
"q2": ...}}``; the pruning library keys components on those six names. Inside them layers keep Flax's automatic
names (``Conv_0`` … ``Conv_3``, ``Dense_0`` … ``Dense_2``, ``LayerNorm_0``). At the default size the online model has
exactly 1,548,360 parameters (COM-PACT, Table 1). Every layer takes its width from ``ModelConfig.width`` (the uniform
width unless ``ModelConfig.widths`` overrides it), so a compacted model (``compacted.compacted_agent``) is a TOLD too.

``TOLD(cfg, matmul="bfloat16")`` (or ``"float16"``) runs the MLPs in 16 bits (the planner's option,
``PlannerConfig.matmul``): matrix products from 16-bit operands accumulated in float32, the hidden layers' bias and
ELU on the float32 sums and their outputs stored in 16 bits (``hidden_layer``), the outputs the planner adds up or
feeds back (latent, reward, π's mean, Q) and the LayerNorm's statistics in float32. Its params are the float32
model's.

Initialisation is TD-MPC's ``orthogonal_init``: orthogonal weights (gain √2 for the ReLU convolutions, 1 for linear
layers), zero biases, and zero last layers for the reward and both Q-functions.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from compact_jax.layers import KeptUnitsLayerNorm
from compact_jax.tdmpc.config import MATMULS, ModelConfig
from compact_jax.tdmpc.hidden_layer import hidden_layer

_LINEAR_INIT = nn.initializers.orthogonal(1.0)
_CONV_INIT = nn.initializers.orthogonal(math.sqrt(2.0))  # nn.init.calculate_gain("relu")
_ZERO = nn.initializers.zeros


def _pixels(obs: jax.Array) -> jax.Array:
    """uint8 observations (..., H, W, C) → float32 images (N, H, W, C) in [0, 1]."""
    return obs.reshape((-1, *obs.shape[-3:])).astype(jnp.float32) / 255.0


def rounded_dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None, *,
                        operand_dtype=jnp.bfloat16):
    """``lax.dot_general`` with both operands rounded to ``operand_dtype`` (bfloat16 or float16) and the products
    accumulated in float32 (XLA's BF16_BF16_F32 / F16_F16_F32 dot algorithms, spelled out: XLA:CPU ignores the
    algorithm, so this is what every backend runs). The product of two such numbers is exact in float32, so only
    the rounding of the operands differs."""
    del precision, preferred_element_type
    return lax.dot_general(lhs.astype(operand_dtype), rhs.astype(operand_dtype), dimension_numbers,
                           preferred_element_type=jnp.float32)


REDUCED_DTYPES = {"bfloat16": jnp.bfloat16, "float16": jnp.float16}  # the 16-bit matmul modes


class HiddenDense(nn.Module):
    """A 16-bit hidden layer with ``nn.Dense``'s parameters (``kernel`` (in, features), ``bias``):
    ``activation(x @ kernel + bias)`` from 16-bit operands, the bias and activation on the float32 sum, one
    rounding to ``dtype`` (``hidden_layer``: one Mosaic GPU kernel on a Hopper GPU, XLA elsewhere)."""

    features: int
    dtype: type
    activation: str | None = "elu"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", _LINEAR_INIT, (x.shape[-1], self.features), jnp.float32)
        bias = self.param("bias", _ZERO, (self.features,), jnp.float32)
        return hidden_layer(x, kernel, bias, dtype=self.dtype, activation=self.activation)


def _layers(matmul: str) -> tuple[Callable[..., jax.Array], dict]:
    """An MLP's hidden layers at precision ``matmul`` — ``hidden(x, features, name, activation)`` — and the
    ``nn.Dense`` arguments of its output layer.

    In bfloat16 or float16 a hidden layer is a ``HiddenDense``: on a GPU the planner's rollouts are bound by moving
    the (samples × 512) hidden activations through memory, so they are stored in 16 bits, and written once (product,
    bias and ELU in one kernel on a Hopper GPU). The output layer keeps float32 outputs (``rounded_dot_general``):
    the latent is fed back for the horizon and the rewards and Q are summed into the value that ranks the
    sequences. float16 keeps TF32's 10-bit mantissa — what a GPU's float32 products round their operands to —
    where bfloat16 keeps 7; its range (65,504) is ~500 × the largest hidden activation of the shipped agent's
    rollouts (130, in pi's second layer).
    """
    if matmul not in MATMULS:
        raise ValueError(f"matmul must be one of {MATMULS}, got {matmul!r}")
    if matmul == "float32":
        def hidden(x, features, name, activation="elu"):
            y = nn.Dense(features, kernel_init=_LINEAR_INIT, bias_init=_ZERO, name=name)(x)
            return nn.elu(y) if activation == "elu" else y

        return hidden, {}
    dtype = REDUCED_DTYPES[matmul]

    def hidden(x, features, name, activation="elu"):
        return HiddenDense(features, dtype, activation, name=name)(x)

    return hidden, {"dot_general": partial(rounded_dot_general, operand_dtype=dtype)}


class Encoder(nn.Module):
    """Pixels (..., H, W, 9) uint8 → latent (..., latent): x/255, 4× (VALID conv, ReLU), flatten, linear.

    ``first_conv``: the first convolution's output (N, H', W', C'), before its ReLU, computed elsewhere
    (``encode_pair``); the encoder then runs from there.
    """

    cfg: ModelConfig

    @nn.compact
    def __call__(self, obs: jax.Array, first_conv: jax.Array | None = None) -> jax.Array:
        batch_shape = obs.shape[:-3]
        x = _pixels(obs) if first_conv is None else first_conv
        for i, (kernel, stride) in enumerate(zip(self.cfg.kernel_sizes, self.cfg.strides)):
            if i > 0 or first_conv is None:
                x = nn.Conv(
                    self.cfg.width(f"encoder/Conv_{i}"),
                    (kernel, kernel),
                    strides=(stride, stride),
                    padding="VALID",
                    kernel_init=_CONV_INIT,
                    bias_init=_ZERO,
                    name=f"Conv_{i}",
                )(x)
            x = nn.relu(x)
        x = x.reshape((x.shape[0], -1))
        z = nn.Dense(self.cfg.width("encoder/Dense_0"), kernel_init=_LINEAR_INIT, bias_init=_ZERO, name="Dense_0")(x)
        return z.reshape((*batch_shape, z.shape[-1]))


class MLP(nn.Module):
    """TD-MPC's ``mlp``: Linear, ELU, Linear, ELU, Linear (used by dynamics, reward and pi); ``hidden``: the two
    hidden widths."""

    hidden: tuple[int, int]
    out_dim: int
    zero_last: bool = False
    matmul: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        hidden, last = _layers(self.matmul)
        x = hidden(x, self.hidden[0], "Dense_0")
        x = hidden(x, self.hidden[1], "Dense_1")
        return nn.Dense(self.out_dim, bias_init=_ZERO, kernel_init=_ZERO if self.zero_last else _LINEAR_INIT,
                        name="Dense_2", **last)(x)


class QFunction(nn.Module):
    """TD-MPC's Q-function: Linear, LayerNorm, tanh, Linear, ELU, Linear(1), last layer zero-initialised.

    The norm is ``KeptUnitsLayerNorm`` (``LayerNorm_0/{scale,bias}``, PyTorch's eps 1e-5): on a dense model it is
    ``nn.LayerNorm``; its statistics skip units whose scale is zero, so a param-masked model equals its compacted one.
    ``hidden``: the two hidden widths.
    """

    hidden: tuple[int, int]
    eps: float
    matmul: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        hidden, last = _layers(self.matmul)
        x = hidden(x, self.hidden[0], "Dense_0", None).astype(jnp.float32)  # the norm's statistics in float32
        x = jnp.tanh(KeptUnitsLayerNorm(epsilon=self.eps, name="LayerNorm_0")(x))
        x = hidden(x, self.hidden[1], "Dense_1")
        return nn.Dense(1, bias_init=_ZERO, kernel_init=_ZERO, name="Dense_2", **last)(x)[..., 0]


def truncated_normal_action(mu: jax.Array, std: jax.Array, key: jax.Array, clip: float = 0.3) -> jax.Array:
    """TD-MPC's ``TruncatedNormal(mu, std).sample(clip=0.3)`` for actions in [-1, 1].

    Noise ``std·ε`` is clipped to ±``clip``; the sum is clamped to [-1 + 1e-6, 1 - 1e-6] with a straight-through
    gradient (the clamp is the identity for backprop, as in TD-MPC).
    """
    eps = jnp.clip(std * jax.random.normal(key, mu.shape, mu.dtype), -clip, clip)
    x = mu + eps
    clamped = jnp.clip(x, -1.0 + 1e-6, 1.0 - 1e-6)
    return x + jax.lax.stop_gradient(clamped - x)


class TOLD(nn.Module):
    """The TOLD model; call its methods through ``model.apply(params, ..., method=TOLD.<name>)``. ``matmul``: the
    MLPs' precision (``"float32"``, or ``"bfloat16"`` / ``"float16"``: see ``_layers``)."""

    cfg: ModelConfig
    matmul: str = "float32"

    def setup(self):
        c, m = self.cfg, self.matmul

        def hidden(name: str) -> tuple[int, int]:
            return c.width(f"{name}/Dense_0"), c.width(f"{name}/Dense_1")

        self._encoder = Encoder(c, name="encoder")
        self._dynamics = MLP(hidden("dynamics"), c.width("dynamics/Dense_2"), matmul=m, name="dynamics")
        self._reward = MLP(hidden("reward"), 1, zero_last=True, matmul=m, name="reward")
        self._pi = MLP(hidden("pi"), c.action_dim, matmul=m, name="pi")
        self._q1 = QFunction(hidden("q1"), c.layer_norm_eps, matmul=m, name="q1")
        self._q2 = QFunction(hidden("q2"), c.layer_norm_eps, matmul=m, name="q2")

    def encode(self, obs: jax.Array, first_conv: jax.Array | None = None) -> jax.Array:
        """``z = h(s)``: uint8 pixels (..., 28, 28, 9) → latent (..., latent_dim, or its compacted width);
        ``first_conv``: see ``Encoder``."""
        return self._encoder(obs, first_conv)

    def next(self, z: jax.Array, a: jax.Array) -> tuple[jax.Array, jax.Array]:
        """One latent step ``(z', r̂) = (d(z, a), R(z, a))``; ``r̂`` has shape ``z.shape[:-1]``."""
        za = jnp.concatenate([z, a], axis=-1)
        return self._dynamics(za), self._reward(za)[..., 0]

    def pi(self, z: jax.Array, std: float | jax.Array = 0.0, key: jax.Array | None = None) -> jax.Array:
        """Policy action ``tanh(π(z))``; with a ``key``, plus TD-MPC's clipped Gaussian noise of scale ``std``."""
        mu = jnp.tanh(self._pi(z))
        if key is None:
            return mu
        return truncated_normal_action(mu, std, key)

    def Q(self, z: jax.Array, a: jax.Array) -> tuple[jax.Array, jax.Array]:  # noqa: N802 (TD-MPC's name)
        """Both state-action values ``(Q1(z, a), Q2(z, a))``, each of shape ``z.shape[:-1]``."""
        za = jnp.concatenate([z, a], axis=-1)
        return self._q1(za), self._q2(za)

    def __call__(self, obs: jax.Array, a: jax.Array):
        """Every component once (used to initialise all parameters): ``(z, z', r̂, π(z), Q1, Q2)``."""
        z = self.encode(obs)
        z_next, r = self.next(z, a)
        q1, q2 = self.Q(z, a)
        return z, z_next, r, self.pi(z), q1, q2


def encode_pair(cfg: ModelConfig, params_a, params_b, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(h_a(obs), h_b(obs))``: the encodings of the same observations by two TOLDs of architecture ``cfg`` (the
    online and the target network of the TD-MPC update), with one pass of their first convolutions: their kernels
    stacked on output channels. On XLA:CPU one convolution of 2×32 output channels costs about what one of 32 does,
    and the first layer is half the encoder's work, so this saves a quarter of encoding twice. Equal to two
    ``encode`` calls up to float rounding (the summation order of the convolution may differ)."""
    conv_a, conv_b = (p["params"]["encoder"]["Conv_0"] for p in (params_a, params_b))
    stride = cfg.strides[0]
    y = jax.lax.conv_general_dilated(
        _pixels(obs), jnp.concatenate([conv_a["kernel"], conv_b["kernel"]], axis=-1), (stride, stride), "VALID",
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
    ) + jnp.concatenate([conv_a["bias"], conv_b["bias"]])
    y_a, y_b = jnp.split(y, [conv_a["kernel"].shape[-1]], axis=-1)
    model = TOLD(cfg)
    return (model.apply(params_a, obs, y_a, method=TOLD.encode), model.apply(params_b, obs, y_b, method=TOLD.encode))


@partial(jax.jit, static_argnums=0)
def init_params(cfg: ModelConfig, key: jax.Array) -> dict:
    """Fresh TOLD variables ``{"params": {...}}`` for ``cfg`` (TD-MPC's orthogonal initialisation; jitted, as
    op-by-op initialisation compiles every layer shape separately)."""
    obs = jnp.zeros((1, *cfg.obs_shape), jnp.uint8)
    a = jnp.zeros((1, cfg.action_dim), jnp.float32)
    return TOLD(cfg).init(key, obs, a)


def abstract_params(cfg: ModelConfig) -> dict:
    """The shapes and dtypes of ``init_params(cfg, key)`` without computing them."""
    return jax.eval_shape(lambda k: init_params(cfg, k), jax.random.key(0))


def count_params(params) -> int:
    """Number of scalars in a params pytree (COM-PACT counts every weight, bias and norm parameter)."""
    return int(sum(math.prod(x.shape) for x in jax.tree.leaves(params)))


def component_param_counts(params) -> dict[str, int]:
    """Parameter count per TOLD component (``encoder``, ``dynamics``, ``reward``, ``pi``, ``q1``, ``q2``)."""
    return {name: count_params(sub) for name, sub in params["params"].items()}


def forward_flops(cfg: ModelConfig) -> dict[str, int]:
    """Analytic FLOPs (2 per multiply-add) of one forward pass of each component for one input.

    Counts the matrix products and convolutions only (biases, activations and norms are O(width) and ignored), at
    the config's per-module widths.
    """
    c, w = cfg, cfg.module_widths()
    size, cin, enc = c.obs_shape[0], c.obs_shape[2], 0
    for i, (k, s) in enumerate(zip(c.kernel_sizes, c.strides)):
        size = (size - k) // s + 1
        cout = w[f"encoder/Conv_{i}"]
        enc += 2 * size * size * k * k * cin * cout
        cin = cout
    latent = w["encoder/Dense_0"]
    enc += 2 * size * size * cin * latent
    za = latent + c.action_dim

    def mlp(name, d_in):
        h0, h1, out = (w[f"{name}/Dense_{k}"] for k in range(3))
        return 2 * (d_in * h0 + h0 * h1 + h1 * out)

    return {
        "encoder": enc,
        "dynamics": mlp("dynamics", za),
        "reward": mlp("reward", za),
        "pi": mlp("pi", latent),
        "q1": mlp("q1", za),
        "q2": mlp("q2", za),
    }
