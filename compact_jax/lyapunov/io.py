"""Orbax checkpoints of trained Lyapunov functions, shipped inside the agent checkpoint they belong to.

V is trained on the latents of one agent's dense encoder, so it lives with that agent:
``<agent checkpoint>/lyapunov/`` (``lyapunov_path``), e.g. ``compact_jax/assets/tdmpc_pendulum/lyapunov/`` for the
shipped agent. ``load_agent`` reads only its own ``metadata.json`` and ``params/``, so the extra folder does not
disturb it; re-saving the agent replaces its folder and, rightly, drops the V trained for the old encoder.

A V checkpoint holds ``metadata.json`` (format, version, the ``LyapunovConfig``, the ``StabilityCriteria`` calibrated
for this V, so that the search, the report and the validation judge with the same verdict, every array's shape, a
fingerprint of the reference encoder's weights and free ``info``) and ``variables/`` (an Orbax PyTree of ``params`` and
``constants``), written and read by ``compact_jax.checkpoint`` (atomically: a hidden temporary folder renamed into
place). Loading raises ``FileNotFoundError`` for a missing one and ``ValueError`` naming the problem
for a corrupt one, one of another kind, or one trained for another encoder.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from compact_jax import checkpoint
from compact_jax.lyapunov.metrics import StabilityCriteria
from compact_jax.lyapunov.model import LyapunovConfig, abstract_variables
from compact_jax.lyapunov.verdict import PhysicalCriteria

LYAPUNOV_FORMAT = "compact_jax.lyapunov"
FORMAT_VERSION = 1
_TREE = "variables"


def lyapunov_path(agent_path: str | os.PathLike) -> Path:
    """Where the Lyapunov function of the agent checkpoint ``agent_path`` is shipped."""
    return Path(agent_path) / "lyapunov"


def encoder_fingerprint(ref_params) -> str:
    """SHA-256 over the reference encoder's arrays (names, shapes, dtypes and bytes), as hex."""
    digest = hashlib.sha256()
    flat = jax.tree_util.tree_flatten_with_path(ref_params["params"]["encoder"])[0]
    for path, leaf in flat:
        arr = np.ascontiguousarray(np.asarray(leaf))
        digest.update(jax.tree_util.keystr(path).encode())
        digest.update(f"{arr.dtype}{arr.shape}".encode())
        digest.update(arr.tobytes())
    return digest.hexdigest()


def save_lyapunov(
    path: str | os.PathLike,
    cfg: LyapunovConfig,
    variables: dict,
    ref_params,
    criteria: StabilityCriteria,
    info: dict[str, Any] | None = None,
    physical: dict[str, PhysicalCriteria] | None = None,
) -> Path:
    """Write V (``variables`` of ``LyapunovNet(cfg)``) trained on the encoder of ``ref_params``, with the criteria
    calibrated for it (V's and, with ``physical``, the physical part's per controller: ``verdict.PhysicalCriteria``),
    to ``path``."""
    found, expected = checkpoint.tree_shapes(variables), checkpoint.tree_shapes(abstract_variables(cfg))
    if found != expected:
        raise ValueError(f"variables do not match LyapunovConfig {cfg}: {sorted(set(found) ^ set(expected))[:5]}")
    metadata = {
        "format": LYAPUNOV_FORMAT,
        "version": FORMAT_VERSION,
        "config": cfg.to_dict(),
        "criteria": criteria.to_dict(),
        **({} if physical is None else {"physical_criteria": {k: c.to_dict() for k, c in physical.items()}}),
        "encoder_fingerprint": encoder_fingerprint(ref_params),
        "arrays": found,
        "info": info or {},
    }
    return checkpoint.save(path, metadata, {_TREE: variables})


def read_lyapunov_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The metadata of a V checkpoint, validated, without loading arrays."""
    path = Path(path)
    return checkpoint.read_metadata(path, LYAPUNOV_FORMAT, FORMAT_VERSION, "Lyapunov checkpoint",
                         f"no Lyapunov function at {path}; train one with `python -m experiments.train_lyapunov`")


def load_lyapunov(path: str | os.PathLike, ref_params=None) -> tuple[LyapunovConfig, dict, dict[str, Any]]:
    """``(cfg, variables, metadata)`` of the V checkpoint at ``path``.

    ``ref_params``: the reference agent the caller scores with; a V trained on another encoder raises
    ``ValueError``.
    """
    path = Path(path)
    metadata = read_lyapunov_metadata(path)
    try:
        cfg = LyapunovConfig.from_dict(metadata["config"])
    except (KeyError, ValueError, TypeError) as e:
        raise ValueError(f"Lyapunov checkpoint {path} is corrupt: bad config in {checkpoint.METADATA} ({e})") from e
    if "criteria" in metadata:  # (one written before the criteria were calibrated with V has none: load_criteria)
        try:
            StabilityCriteria.from_dict(metadata["criteria"])
        except (TypeError, ValueError) as e:
            raise ValueError(f"Lyapunov checkpoint {path} is corrupt: bad criteria in {checkpoint.METADATA} ({e})"
                             ) from None
    if ref_params is not None:
        latent_dim = jax.eval_shape(lambda p: p, ref_params)["params"]["encoder"]["Dense_0"]["bias"].shape[0]
        if latent_dim != cfg.latent_dim:
            raise ValueError(
                f"Lyapunov function {path} takes latents of size {cfg.latent_dim}, the agent's are {latent_dim}"
            )
        if metadata.get("encoder_fingerprint") != encoder_fingerprint(ref_params):
            raise ValueError(
                f"Lyapunov function {path} was trained on another agent's encoder; retrain it with "
                "`python -m experiments.train_lyapunov --checkpoint <agent>`"
            )
    variables = checkpoint.restore(path, _TREE, checkpoint.tree_shapes(abstract_variables(cfg)), check_finite=True)
    return cfg, jax.tree.map(jnp.asarray, variables), metadata


def load_criteria(metadata: dict[str, Any]) -> StabilityCriteria:
    """The ``StabilityCriteria`` stored with a V (``load_lyapunov``'s metadata); a V saved without them (an older
    format) raises ``ValueError``: retrain it."""
    if "criteria" not in metadata:
        raise ValueError("this Lyapunov checkpoint carries no valid stability criteria (written before they were "
                         "calibrated with V); retrain it with `python -m experiments.train_lyapunov`")
    try:
        return StabilityCriteria.from_dict(metadata["criteria"])
    except (TypeError, ValueError) as e:
        raise ValueError(f"this Lyapunov checkpoint's stability criteria are invalid ({e}); recalibrate them with "
                         "`python -m experiments.train_lyapunov --recalibrate --out <its folder>`") from None


def load_physical_criteria(metadata: dict[str, Any], controller: str) -> PhysicalCriteria:
    """The physical part's ``PhysicalCriteria`` of the dense ``controller`` loop, calibrated with a V
    (``load_lyapunov``'s metadata); a V calibrated before the verdict had its physical part, or without that
    controller, raises ``ValueError``: recalibrate it."""
    stored = metadata.get("physical_criteria")
    if not isinstance(stored, dict) or not stored:
        raise ValueError("this Lyapunov checkpoint carries no physical criteria (calibrated before the verdict had its "
                         "physical part); recalibrate it with `python -m experiments.train_lyapunov --recalibrate "
                         "--out <its folder> --calib-controllers policy plan`")
    if controller not in stored:
        raise ValueError(f"this Lyapunov checkpoint's physical criteria were calibrated on the {sorted(stored)} loops, "
                         f"not on {controller!r}; recalibrate it with `python -m experiments.train_lyapunov "
                         f"--recalibrate --out <its folder> --calib-controllers {' '.join(sorted(stored))} {controller}`")
    try:
        return PhysicalCriteria.from_dict(stored[controller])
    except (TypeError, ValueError) as e:
        raise ValueError(f"this Lyapunov checkpoint's physical criteria of {controller!r} are invalid: {e}") from e
