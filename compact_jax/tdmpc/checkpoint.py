"""Orbax checkpoints of TD-MPC agents and training runs, validated on load and written atomically.

Two kinds of checkpoint directory, each holding ``metadata.json`` (format, version, the full ``TDMPCConfig``,
every array's path and shape) and one Orbax PyTree:

- an *agent* (``save_agent`` / ``load_agent``): ``params/`` with the online TOLD variables. The package ships one
  at ``compact_jax/assets/tdmpc_pendulum/`` (``default_checkpoint_path()``), loaded by every experiment unless a
  ``--checkpoint`` says otherwise;
- a *training* checkpoint (``save_training`` / ``load_training``): ``state/`` with the train state (params, target
  params, both optimiser states, update count) and the replay buffer, plus the loop's progress in the metadata,
  enough for ``--resume`` to continue exactly.

An agent's metadata may carry more JSON sections (``extra``): a pruned agent keeps its pruning plan there
(``compact_jax.search.compacted``). Folders are written and read by ``compact_jax.checkpoint`` (atomic; a missing
checkpoint raises ``FileNotFoundError``, a corrupt one, one of another kind, or one whose architecture differs from
the expected ``ValueError`` naming the problem).
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path
from typing import Any

import flax.serialization
import jax
import jax.numpy as jnp

from compact_jax import checkpoint
from compact_jax.envs import PendulumConfig, PendulumSwingup
from compact_jax.tdmpc.config import ModelConfig, TDMPCConfig
from compact_jax.tdmpc.model import abstract_params, count_params

AGENT_FORMAT = "compact_jax.tdmpc.agent"
TRAINING_FORMAT = "compact_jax.tdmpc.training"
FORMAT_VERSION = 1


def default_checkpoint_path() -> Path:
    """The agent shipped with the package (``compact_jax/assets/tdmpc_pendulum``)."""
    return Path(str(resources.files("compact_jax"))) / "assets" / "tdmpc_pendulum"


# -- agents ------------------------------------------------------------------------------------------------------
def save_agent(path: str | os.PathLike, cfg: TDMPCConfig, params, info: dict[str, Any] | None = None, *,
               integrator: str, extra: dict[str, Any] | None = None) -> Path:
    """Write an agent checkpoint (``params`` for ``cfg``; ``integrator``: the env dynamics it was trained on;
    ``info``: free JSON metadata, e.g. its eval return; ``extra``: more top-level JSON sections, e.g. ``pruning``)."""
    shapes = checkpoint.tree_shapes(params)
    checkpoint.check_layout(f"params for {path}", shapes, checkpoint.tree_shapes(abstract_params(cfg.model)))
    reserved = {"format", "version", "config", "env", "total_params", "arrays", "info"} & set(extra or {})
    if reserved:
        raise ValueError(f"extra metadata may not replace {sorted(reserved)}")
    metadata = {
        "format": AGENT_FORMAT,
        "version": FORMAT_VERSION,
        "config": cfg.to_dict(),
        "env": {"integrator": integrator},
        "total_params": count_params(params),
        "arrays": shapes,
        "info": info or {},
        **(extra or {}),
    }
    return checkpoint.save(path, metadata, {"params": params})


def load_agent(path: str | os.PathLike | None = None, expect: ModelConfig | None = None) -> tuple[TDMPCConfig, dict]:
    """``(cfg, params)`` of an agent checkpoint (default: the shipped one).

    ``expect``: the architecture the caller needs; a checkpoint of another one raises ``ValueError``.
    """
    path = default_checkpoint_path() if path is None else Path(path)
    metadata = _read_metadata(path, AGENT_FORMAT)
    cfg = _config(metadata, path)
    if expect is not None and cfg.model != expect:
        raise ValueError(f"checkpoint {path} has another architecture: {_config_diff(cfg.model, expect)}")
    params = checkpoint.restore(path, "params", checkpoint.tree_shapes(abstract_params(cfg.model)), check_finite=True)
    return cfg, jax.tree.map(jnp.asarray, params)


def read_agent_info(path: str | os.PathLike | None = None) -> dict[str, Any]:
    """The metadata of an agent checkpoint (config, ``total_params``, ``info``) without loading arrays."""
    path = default_checkpoint_path() if path is None else Path(path)
    return _read_metadata(path, AGENT_FORMAT)


def read_agent_config(path: str | os.PathLike | None = None) -> TDMPCConfig:
    """The ``TDMPCConfig`` of an agent checkpoint (default: the shipped one) without loading arrays, every field
    checked (``ValueError`` naming the checkpoint, its metadata file and the field)."""
    path = default_checkpoint_path() if path is None else Path(path)
    return _config(_read_metadata(path, AGENT_FORMAT), path)


def checkpoint_integrator(metadata: dict[str, Any]) -> str:
    """The env integrator a checkpoint's agent was trained on; checkpoints written before the choice existed
    were all trained on RK4."""
    env = metadata.get("env", {})
    if not isinstance(env, dict) or not isinstance(env.get("integrator", "rk4"), str):
        raise ValueError(f"corrupt checkpoint metadata: its env block must be a dict naming the integrator, got {env!r}")
    return env.get("integrator", "rk4")


def agent_env(path: str | os.PathLike | None = None) -> PendulumSwingup:
    """The pendulum with the dynamics the agent at ``path`` (default: the shipped one) was trained on."""
    return PendulumSwingup(PendulumConfig(integrator=checkpoint_integrator(read_agent_info(path))))


# -- training runs -----------------------------------------------------------------------------------------------
def save_training(path: str | os.PathLike, cfg: TDMPCConfig, state: dict[str, Any], progress: dict[str, Any], *,
                  integrator: str) -> Path:
    """Write a training checkpoint: ``state`` is a pytree of arrays (train state, buffer, ...), ``progress`` the
    loop's JSON-ready counters and log, ``integrator`` the env dynamics."""
    tree = flax.serialization.to_state_dict(state)
    metadata = {
        "format": TRAINING_FORMAT,
        "version": FORMAT_VERSION,
        "config": cfg.to_dict(),
        "env": {"integrator": integrator},
        "arrays": checkpoint.tree_shapes(tree),
        "progress": progress,
    }
    return checkpoint.save(path, metadata, {"state": tree})


def read_training_metadata(path: str | os.PathLike) -> tuple[TDMPCConfig, dict[str, Any], str]:
    """``(cfg, progress, integrator)`` of a training checkpoint, without loading its arrays."""
    path = Path(path)
    metadata = _read_metadata(path, TRAINING_FORMAT)
    if not isinstance(metadata.get("progress"), dict):
        raise ValueError(f"checkpoint {path} is corrupt: no progress dict in {checkpoint.METADATA}")
    return _config(metadata, path), metadata["progress"], checkpoint_integrator(metadata)


def load_training(path: str | os.PathLike, target: dict[str, Any]) -> dict[str, Any]:
    """The state saved by ``save_training``; ``target`` is a pytree (arrays or ``jax.ShapeDtypeStruct``) with the
    structure and shapes the state must have (a mismatch raises ``ValueError``)."""
    path = Path(path)
    _read_metadata(path, TRAINING_FORMAT)
    expected = flax.serialization.to_state_dict(target)
    restored = checkpoint.restore(path, "state", checkpoint.tree_shapes(expected), check_finite=False)
    return flax.serialization.from_state_dict(target, jax.tree.map(jnp.asarray, restored))


def latest_training_checkpoint(directory: str | os.PathLike) -> Path | None:
    """The newest ``step_*`` training checkpoint in ``directory`` (``None`` if there is none)."""
    directory = Path(directory)
    if not directory.is_dir():
        return None
    steps = sorted(p for p in directory.glob("step_*") if p.is_dir() and (p / checkpoint.METADATA).is_file())
    return steps[-1] if steps else None


# -- internals ---------------------------------------------------------------------------------------------------
def _config_diff(found: ModelConfig, expected: ModelConfig) -> str:
    diffs = [
        f"{name}={getattr(found, name)!r} (expected {getattr(expected, name)!r})"
        for name in found.__dataclass_fields__
        if getattr(found, name) != getattr(expected, name)
    ]
    return ", ".join(diffs)


def _read_metadata(path: Path, kind: str) -> dict[str, Any]:
    return checkpoint.read_metadata(path, kind, FORMAT_VERSION, "TD-MPC checkpoint")


def _config(metadata: dict[str, Any], path: Path) -> TDMPCConfig:
    try:
        return TDMPCConfig.from_dict(metadata["config"])
    except (KeyError, ValueError) as e:
        raise ValueError(f"checkpoint {path} is corrupt: bad config in {checkpoint.METADATA} ({e})") from e
