"""A neural Lyapunov function on TD-MPC's latent space (COM-PACT, Sec. "Performance Evaluation Function").

    w(z) = c · ( ‖φ(ẑ) − φ(ẑ*)‖² + ε‖ẑ − ẑ*‖² ),     ẑ = z / s  (per-dimension scale s of the latents)
    V(z) = g(w(z)),   g(w) = (1 + κ) w² / (w + κ)

with ``z*`` the latent of the upright pendulum at rest (three identical upright frames) under the dense reference
encoder, ``φ`` an MLP and ``c > 0`` a calibration constant (``V ≈ 1`` at a typical start once trained, see
``compact_jax.lyapunov.train``). ``w`` is the positive definite form of Chang et al. 2019 / REFERENCE.md "Neural
Lyapunov functions": both terms are sums of squares and the second is > 0 for ``z ≠ z*``. ``g`` is strictly
increasing with ``g(0) = 0`` and ``g(1) = 1``, so V is positive definite too and decreases exactly where ``w``
does; below the knee ``κ`` it is quadratic (``g(w) ≈ w²/κ``), which keeps the small residual of a learned ``w``
around a balancing pendulum (which never sits exactly at z*) from reading as a distance from equilibrium.

``V(z*) = 0`` holds *exactly*, not just up to rounding: the network works on ``u = (z − z*)/s`` and every hidden
layer is ``g(x) = σ(Wx + b) − σ(b)``, the output layer ``Wx`` without bias, so ``u = 0`` gives exactly zero at
every layer (``W·0 = 0``, ``0 + b = b``, ``σ(b) − σ(b) = 0``). This ``φ₀(u)`` is exactly ``φ(ẑ) − φ(ẑ*)`` for the
ordinary MLP ``φ`` with the same weights: each layer's constant offset ``σ(b)`` is absorbed by the next layer's bias,
so nothing is lost in expressiveness.

The trainable weights are in the ``"params"`` collection; ``z*``, ``s`` and ``c`` are non-trainable and live in
their own ``"constants"`` collection (set with ``init_lyapunov``), so an optimiser over ``variables["params"]``
never touches them.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from compact_jax.fields import check_field_types

CONSTANTS = "constants"
_ACTIVATIONS = {"tanh": jnp.tanh, "softplus": jax.nn.softplus}


@dataclasses.dataclass(frozen=True)
class LyapunovConfig:
    """Architecture of ``LyapunovNet``: φ is ``latent_dim → hidden… → features``.

    ``eps``: weight ε of the quadratic term that makes V strictly positive away from z* (in standardised units);
    ``knee``: κ of the output map ``g`` (0 makes ``V = w``).
    """

    latent_dim: int = 50
    hidden: tuple[int, ...] = (128, 128)
    features: int = 64
    eps: float = 1e-5
    knee: float = 1.0
    activation: str = "tanh"

    def __post_init__(self):
        object.__setattr__(self, "hidden", tuple(self.hidden))  # a list would make the config unhashable for jit
        if self.latent_dim < 1 or self.features < 1 or any(h < 1 for h in self.hidden):
            raise ValueError(
                f"latent_dim, features and hidden widths must be >= 1, got {self.latent_dim}, {self.features}, "
                f"{self.hidden}"
            )
        if not self.eps > 0:
            raise ValueError(f"eps must be > 0 for V to be positive definite, got {self.eps}")
        if not self.knee >= 0:
            raise ValueError(f"knee must be >= 0, got {self.knee}")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"unknown activation {self.activation!r}; choose one of {sorted(_ACTIVATIONS)}")

    @classmethod
    def default(cls) -> "LyapunovConfig":
        """φ = 50 → 128 → 128 → 64 with tanh, for TD-MPC's 50-dimensional latent."""
        return cls()

    @classmethod
    def for_latent(cls, latent_dim: int, **changes) -> "LyapunovConfig":
        """``default()`` on a latent of another size (e.g. ``TDMPCConfig.tiny()``'s 8)."""
        return dataclasses.replace(cls(), latent_dim=latent_dim, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "LyapunovConfig":
        """Inverse of ``to_dict``; unknown or missing keys and a field of the wrong type raise ``ValueError``."""
        names = {f.name for f in dataclasses.fields(cls)}
        if not isinstance(d, dict) or set(d) != names:
            found = sorted(d) if isinstance(d, dict) else type(d).__name__
            raise ValueError(f"not a LyapunovConfig dict: fields {found}, expected {sorted(names)}")
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        check_field_types(cls, values, "config")  # each field's type (a NaN eps, a "50" latent_dim), named
        return cls(**values)


class _ZeroPreservingDense(nn.Module):
    """``σ(Wx + b) − σ(b)``: an ordinary dense layer shifted so that ``x = 0`` maps to exactly 0."""

    features: int
    activation: str

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (x.shape[-1], self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
        sigma = _ACTIVATIONS[self.activation]
        return sigma(x @ kernel + bias) - sigma(bias)


class LyapunovNet(nn.Module):
    """``V(z)`` for latents ``z`` of shape ``(..., latent_dim)`` → ``(...)``; see the module docstring."""

    cfg: LyapunovConfig

    @nn.compact
    def __call__(self, z: jax.Array) -> jax.Array:
        c = self.cfg
        d = c.latent_dim
        if z.shape[-1] != d:
            raise ValueError(f"LyapunovNet expects latents of size {d} on the last axis, got shape {z.shape}")
        z_star = self.variable(CONSTANTS, "z_star", jnp.zeros, (d,), jnp.float32).value
        scale = self.variable(CONSTANTS, "scale", jnp.ones, (d,), jnp.float32).value
        out_scale = self.variable(CONSTANTS, "out_scale", jnp.ones, (), jnp.float32).value
        u = (z.astype(jnp.float32) - z_star) / scale
        h = u
        for i, width in enumerate(c.hidden):
            h = _ZeroPreservingDense(width, c.activation, name=f"layer_{i}")(h)
        phi = nn.Dense(c.features, use_bias=False, kernel_init=nn.initializers.lecun_normal(), name="out")(h)
        w = out_scale * (jnp.sum(phi**2, axis=-1) + c.eps * jnp.sum(u**2, axis=-1))
        return knee_map(w, c.knee)


def knee_map(w: jax.Array, knee: float) -> jax.Array:
    """``g(w) = (1 + κ) w² / (w + κ)`` (the identity for κ = 0): strictly increasing on w ≥ 0, g(0) = 0, g(1) = 1."""
    if knee == 0:
        return w
    return (1.0 + knee) * w**2 / (w + knee)


def inverse_knee_map(v: jax.Array, knee: float) -> jax.Array:
    """``w`` with ``knee_map(w, knee) = v`` for v ≥ 0 (the positive root of ``(1 + κ) w² − v w − v κ = 0``)."""
    if knee == 0:
        return v
    return (v + jnp.sqrt(v**2 + 4.0 * (1.0 + knee) * knee * v)) / (2.0 * (1.0 + knee))


def init_lyapunov(
    cfg: LyapunovConfig,
    key: jax.Array,
    z_star: jax.Array,
    scale: jax.Array | None = None,
    out_scale: float | jax.Array = 1.0,
) -> dict:
    """Fresh variables ``{"params": ..., "constants": {"z_star", "scale", "out_scale"}}`` of ``LyapunovNet(cfg)``.

    ``scale``: per-dimension latent scale (default ones); it must be finite and > 0.
    """
    z_star = jnp.asarray(z_star, jnp.float32)
    scale = jnp.ones_like(z_star) if scale is None else jnp.asarray(scale, jnp.float32)
    if z_star.shape != (cfg.latent_dim,) or scale.shape != (cfg.latent_dim,):
        raise ValueError(
            f"z_star and scale must have shape ({cfg.latent_dim},), got {z_star.shape} and {scale.shape}"
        )
    if not bool(jnp.all(jnp.isfinite(z_star))):
        raise ValueError("z_star must be finite")
    if not bool(jnp.all(jnp.isfinite(scale) & (scale > 0))):
        raise ValueError("scale must be finite and > 0 in every dimension")
    params = _init_params(cfg, key)
    return {"params": params, CONSTANTS: constants(z_star, scale, out_scale)}


def constants(z_star: jax.Array, scale: jax.Array, out_scale: float | jax.Array = 1.0) -> dict[str, jax.Array]:
    """The ``"constants"`` collection of a ``LyapunovNet``."""
    return {
        "z_star": jnp.asarray(z_star, jnp.float32),
        "scale": jnp.asarray(scale, jnp.float32),
        "out_scale": jnp.asarray(out_scale, jnp.float32),
    }


@partial(jax.jit, static_argnums=0)
def _init_params(cfg: LyapunovConfig, key: jax.Array) -> dict:
    return LyapunovNet(cfg).init(key, jnp.zeros((1, cfg.latent_dim), jnp.float32))["params"]


def abstract_variables(cfg: LyapunovConfig) -> dict:
    """Shapes and dtypes of the variables of ``LyapunovNet(cfg)`` (for checkpoint validation)."""
    return jax.eval_shape(lambda k: LyapunovNet(cfg).init(k, jnp.zeros((1, cfg.latent_dim))), jax.random.key(0))


def lyapunov_value(cfg: LyapunovConfig, variables: dict, z: jax.Array) -> jax.Array:
    """``V(z)`` for any leading batch shape (pure; jit/vmap at the edge)."""
    return LyapunovNet(cfg).apply(variables, z)
