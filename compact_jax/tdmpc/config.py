"""Configuration of the TD-MPC agent: the TOLD model, the MPPI planner and training.

Every value of ``TDMPCConfig.default()`` is TD-MPC's (Hansen, Wang & Su, 2022, Table/Appendix "hyperparameters",
pixel settings) at the seed paper's 28×28 pendulum (COM-PACT, Table 1); the few that must change with the image
size are documented where they are set. ``TDMPCConfig.cpu()`` only lightens the planner used while *collecting*
training data; ``TDMPCConfig.tiny()`` is a toy-sized agent for tests.

All configs are frozen, hashable dataclasses, so they can be static arguments of ``jax.jit``; ``to_dict`` /
``from_dict`` round-trip them through JSON (checkpoint metadata).
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Mapping
from typing import Any

from compact_jax.fields import check_field_types
from compact_jax.presets import preset


@dataclasses.dataclass(frozen=True)
class Schedule:
    """TD-MPC's ``linear(init, final, duration)`` schedule over agent steps (Hansen et al. 2022, App. B)."""

    init: float
    final: float
    duration: int

    def __post_init__(self):
        if self.duration < 0:
            raise ValueError(f"schedule duration must be >= 0, got {self.duration}")

    def value(self, step: int) -> float:
        """The scheduled value after ``step`` agent steps: linear from ``init`` to ``final``, then constant."""
        if self.duration == 0:
            return float(self.final)
        mix = min(max(step / self.duration, 0.0), 1.0)
        return float((1.0 - mix) * self.init + mix * self.final)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The TOLD model (Hansen et al. 2022, Sec. 3 and App. C) for pixel observations.

    The encoder is four VALID convolutions (kernels 7, 5, 3, 3) with ``num_channels`` channels; TD-MPC uses
    stride 2 everywhere at 84×84, which at 28×28 would shrink the image to nothing, so the seed paper's
    1,548,360-parameter model uses strides (2, 1, 1, 1): 28 → 11 → 7 → 5 → 3, i.e. 3·3·32 = 288 features.

    ``widths``: per-module output widths that override the uniform ones, as ``(module path, features)`` pairs keyed
    like the widths ``compact_jax.pruning.compact`` returns (``"encoder/Conv_1"``, ``"pi/Dense_0"``, …); a compacted
    model is ``cfg.with_widths(widths)``. The scalar heads (``reward``, ``q1``, ``q2``: 1) and the policy output
    (``action_dim``) are fixed; the latent may shrink, but ``encoder/Dense_0`` and ``dynamics/Dense_2`` produce the
    same latent, so they must keep one width. Stored canonically — sorted, without entries equal to the uniform
    width — so equal architectures compare (and hash) equal.
    """

    obs_shape: tuple[int, int, int] = (28, 28, 9)
    action_dim: int = 1
    num_channels: int = 32
    kernel_sizes: tuple[int, ...] = (7, 5, 3, 3)
    strides: tuple[int, ...] = (2, 1, 1, 1)
    latent_dim: int = 50
    mlp_dim: int = 512
    layer_norm_eps: float = 1e-5  # PyTorch's nn.LayerNorm default, as in TD-MPC's Q-functions
    widths: tuple[tuple[str, int], ...] = ()

    def __post_init__(self):
        for name in ("action_dim", "num_channels", "latent_dim", "mlp_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if len(self.obs_shape) != 3 or min(self.obs_shape) < 1:
            raise ValueError(f"obs_shape must be three sizes >= 1 (height, width, channels), got {self.obs_shape}")
        if any(k < 1 for k in self.kernel_sizes) or any(s < 1 for s in self.strides):
            raise ValueError(f"kernel_sizes and strides must be >= 1, got {self.kernel_sizes}, {self.strides}")
        if not self.layer_norm_eps > 0:
            raise ValueError(f"layer_norm_eps must be > 0, got {self.layer_norm_eps}")
        if len(self.kernel_sizes) != len(self.strides):
            raise ValueError(
                f"kernel_sizes {self.kernel_sizes} and strides {self.strides} must have the same length"
            )
        size = self.obs_shape[0]
        for k, s in zip(self.kernel_sizes, self.strides):
            size = (size - k) // s + 1
            if size < 1:
                raise ValueError(
                    f"encoder kernels {self.kernel_sizes} / strides {self.strides} shrink a "
                    f"{self.obs_shape[0]}-pixel image below one pixel"
                )
        object.__setattr__(self, "widths", self._canonical_widths(self.widths))

    def _uniform_widths(self) -> dict[str, int]:
        """Every module's width without overrides: conv channels, the latent, hidden and output features."""
        w = {f"encoder/Conv_{i}": self.num_channels for i in range(len(self.kernel_sizes))}
        w["encoder/Dense_0"] = self.latent_dim
        for head, out in (("dynamics", self.latent_dim), ("reward", 1), ("pi", self.action_dim), ("q1", 1), ("q2", 1)):
            w.update({f"{head}/Dense_0": self.mlp_dim, f"{head}/Dense_1": self.mlp_dim, f"{head}/Dense_2": out})
        return w

    def _canonical_widths(self, widths) -> tuple[tuple[str, int], ...]:
        uniform = self._uniform_widths()
        seen: dict[str, int] = {}
        for item in widths:
            try:
                path, n = item
            except (TypeError, ValueError):
                raise ValueError(f"widths entries must be (module path, features) pairs, got {item!r}") from None
            if path not in uniform:
                raise ValueError(f"widths: unknown module path {path!r}; the modules are {sorted(uniform)}")
            if path in seen:
                raise ValueError(f"widths: module path {path!r} is given twice")
            if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 1:
                raise ValueError(f"widths: module {path!r} needs an integer width >= 1, got {n!r}")
            seen[path] = int(n)
        fixed = {"reward/Dense_2": 1, "pi/Dense_2": self.action_dim, "q1/Dense_2": 1, "q2/Dense_2": 1}
        for path, n in fixed.items():
            if seen.get(path, n) != n:
                raise ValueError(f"widths: module {path!r} is a fixed output of width {n}, got {seen[path]}")
        latent = (seen.get("encoder/Dense_0", self.latent_dim), seen.get("dynamics/Dense_2", self.latent_dim))
        if latent[0] != latent[1]:
            raise ValueError(
                f"widths: encoder/Dense_0 ({latent[0]}) and dynamics/Dense_2 ({latent[1]}) both produce the latent, "
                "so they need the same width"
            )
        return tuple(sorted((p, n) for p, n in seen.items() if n != uniform[p]))

    def module_widths(self) -> dict[str, int]:
        """``{module path: features}`` of every module with a kernel (the mapping ``compact`` returns)."""
        return {**self._uniform_widths(), **dict(self.widths)}

    def width(self, module: str) -> int:
        """Output features of ``module`` (e.g. ``"pi/Dense_0"``), with its override if any."""
        widths = self.module_widths()
        if module not in widths:
            raise ValueError(f"unknown module path {module!r}; the modules are {sorted(widths)}")
        return widths[module]

    def with_widths(self, widths: Mapping[str, int]) -> "ModelConfig":
        """This architecture with per-module ``widths`` (e.g. those ``compact`` returns) replacing the overrides."""
        return dataclasses.replace(self, widths=tuple(widths.items()))

    @property
    def encoder_out_size(self) -> int:
        """Spatial size of the last conv's output (3 for the default 28×28 encoder)."""
        size = self.obs_shape[0]
        for k, s in zip(self.kernel_sizes, self.strides):
            size = (size - k) // s + 1
        return size


MATMULS = ("float32", "bfloat16", "float16")  # PlannerConfig.matmul: the planner MLPs' precision


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """MPPI planning in TOLD's latent space (Hansen et al. 2022, Alg. 1 and App. B).

    ``num_pi_trajs`` = int(mixture_coef · num_samples) = int(0.05 · 512) = 25 trajectories come from the policy.
    ``matmul``: the precision of the matrix products of the MLPs the planner rolls out (dynamics, reward, pi, Q;
    not the encoder): ``"float32"`` (TD-MPC's), ``"bfloat16"`` or ``"float16"`` (operands rounded to 16 bits,
    products accumulated in float32, the hidden layers' bias and ELU in float32 and their outputs stored in 16 bits,
    the MLPs' outputs in float32: ``model._layers``, ``hidden_layer`` — tensor-core speed, half the activation bytes
    and, on a Hopper GPU, one kernel per hidden layer; an option for the search, kept only where it changes no
    stability verdict, see ``benchmarks.search_throughput``).
    """

    horizon: int = 5
    iterations: int = 6
    num_samples: int = 512
    num_pi_trajs: int = 25
    num_elites: int = 64
    temperature: float = 0.5
    momentum: float = 0.1
    min_std: float = 0.05
    max_std: float = 2.0
    discount: float = 0.99
    matmul: str = "float32"

    def __post_init__(self):
        if self.matmul not in MATMULS:
            raise ValueError(f"matmul must be one of {MATMULS}, got {self.matmul!r}")
        if self.horizon < 1 or self.iterations < 1:
            raise ValueError(f"horizon and iterations must be >= 1, got {self.horizon}, {self.iterations}")
        if self.num_samples < 1 or self.num_pi_trajs < 0:
            raise ValueError(f"num_samples must be >= 1 and num_pi_trajs >= 0, got {self.num_samples}, "
                             f"{self.num_pi_trajs}")
        if not (self.temperature > 0 and 0 <= self.momentum <= 1 and 0 < self.discount <= 1):
            raise ValueError(f"need temperature > 0, momentum in [0, 1] and discount in (0, 1], got "
                             f"{self.temperature}, {self.momentum}, {self.discount}")
        if not 1 <= self.num_elites <= self.num_samples + self.num_pi_trajs:
            raise ValueError(
                f"num_elites={self.num_elites} must be in [1, num_samples + num_pi_trajs = "
                f"{self.num_samples + self.num_pi_trajs}]"
            )
        if not 0 < self.min_std <= self.max_std:
            raise ValueError(f"need 0 < min_std <= max_std, got {self.min_std}, {self.max_std}")

    @classmethod
    def light(cls) -> "PlannerConfig":
        """A ~5× cheaper planner for collecting data on CPU: 3 iterations of 256 + 12 samples, 32 elites.

        Keeps TD-MPC's elite fraction (1/8) and mixture coefficient (0.05); evaluation always uses the full planner.
        """
        return cls(iterations=3, num_samples=256, num_pi_trajs=12, num_elites=32)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """TD-MPC learning (Hansen et al. 2022, Eqs. 3-5 and App. B, pixel settings).

    Steps are agent steps (one per action, i.e. 8 physics steps); one episode is 125 of them.
    ``buffer_capacity`` (steps): TD-MPC keeps min(train steps, 10⁶); a fixed 10⁶ (2.4 GB of frames) is the same for
    any run we make and lets ``--steps`` be extended on resume.
    ``aug_pad``: TD-MPC pads ``img_size // 21`` pixels (4 at 84 px) for its random shift; at 28 px that is 1.
    ``updates_per_step``: gradient updates per collected agent step (TD-MPC: 1).
    ``collect_planner``: planner used while collecting data (``None`` = the agent's planner); evaluation always
    uses the agent's planner.
    ``lr_decay_start`` / ``lr_decay_steps`` / ``lr_final``: optional linear decay of both Adams' learning rate from
    ``lr`` to ``lr_final`` over ``lr_decay_steps`` agent steps from agent step ``lr_decay_start`` (counted in
    updates, ``updates_per_step`` per agent step). ``None`` (the default) keeps TD-MPC's constant rate. Not in
    TD-MPC: it lets a long run settle instead of drifting once the exploration schedules have ended.
    """

    steps: int = 100_000
    batch_size: int = 256
    lr: float = 3e-4
    consistency_coef: float = 2.0
    reward_coef: float = 0.5
    value_coef: float = 0.1
    rho: float = 0.5
    grad_clip_norm: float = 10.0
    tau: float = 0.01
    update_freq: int = 2
    seed_steps: int = 5000
    std_schedule: Schedule = Schedule(0.5, 0.05, 25_000)
    horizon_schedule: Schedule = Schedule(1, 5, 25_000)
    per_alpha: float = 0.6
    per_beta: float = 0.4
    buffer_capacity: int = 1_000_000
    aug_pad: int = 1
    num_envs: int = 1
    updates_per_step: float = 1.0
    eval_every: int = 5_000
    eval_episodes: int = 10
    checkpoint_every: int = 10_000
    collect_planner: PlannerConfig | None = None
    lr_decay_start: int | None = None
    lr_decay_steps: int = 10_000
    lr_final: float = 3e-5

    def __post_init__(self):
        for name in ("steps", "batch_size", "num_envs", "update_freq", "eval_episodes", "eval_every",
                     "checkpoint_every", "buffer_capacity"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.seed_steps < 0 or self.aug_pad < 0:
            raise ValueError(f"seed_steps and aug_pad must be >= 0, got {self.seed_steps}, {self.aug_pad}")
        if self.updates_per_step <= 0:
            raise ValueError(f"updates_per_step must be > 0, got {self.updates_per_step}")
        if self.lr_decay_start is not None and (self.lr_decay_start < 0 or self.lr_decay_steps < 1
                                                or not 0 < self.lr_final <= self.lr):
            raise ValueError(f"lr decay needs lr_decay_start >= 0, lr_decay_steps >= 1 and 0 < lr_final <= lr, got "
                             f"{self.lr_decay_start}, {self.lr_decay_steps}, {self.lr_final} (lr {self.lr})")


@dataclasses.dataclass(frozen=True)
class TDMPCConfig:
    """Model, planner and training settings of one TD-MPC agent."""

    model: ModelConfig = ModelConfig()
    planner: PlannerConfig = PlannerConfig()
    train: TrainConfig = TrainConfig()

    def __post_init__(self):
        if self.train.horizon_schedule.final > self.planner.horizon:
            raise ValueError(
                f"horizon schedule ends at {self.train.horizon_schedule.final} > planner horizon "
                f"{self.planner.horizon}"
            )

    @preset
    def default(cls) -> "TDMPCConfig":
        """TD-MPC's pixel settings on the 28×28 pendulum (1,548,360 parameters)."""
        return cls()

    @preset
    def cpu(cls) -> "TDMPCConfig":
        """``default()`` with the light planner (``PlannerConfig.light()``) for data collection on a small CPU."""
        return cls(train=TrainConfig(collect_planner=PlannerConfig.light(), eval_every=10_000))

    @preset
    def tiny(cls) -> "TDMPCConfig":
        """A toy agent for tests: narrow networks, horizon 3 (not scheduled), 2 planner iterations of 16 + 4
        samples, batch 32 at TD-MPC's state-based learning rate 1e-3; 2 rounds of 2 parallel planned episodes (no
        random seed phase), evaluated on 2 episodes, so one compiled planner serves collection and evaluation."""
        return cls(
            model=ModelConfig(num_channels=4, latent_dim=8, mlp_dim=16),
            planner=PlannerConfig(horizon=3, iterations=2, num_samples=16, num_pi_trajs=4, num_elites=4),
            train=TrainConfig(
                steps=500,
                batch_size=32,
                lr=1e-3,
                seed_steps=0,
                std_schedule=Schedule(0.5, 0.05, 500),
                horizon_schedule=Schedule(3, 3, 0),
                num_envs=2,
                eval_every=500,
                eval_episodes=2,
                checkpoint_every=500,
                buffer_capacity=2_000,
            ),
        )

    def replace(self, **changes) -> "TDMPCConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready nested dict (tuples become lists)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TDMPCConfig":
        """Inverse of ``to_dict``; unknown keys, missing sections and a field of the wrong type (a string for an
        integer, a bool for a number, a NaN or an infinity) raise ``ValueError`` naming the field
        (``"model.mlp_dim must be an integer, got '512'"``). Other missing fields take their defaults (checkpoints
        written before the field existed)."""
        if not isinstance(d, Mapping):
            raise ValueError(f"not a TDMPCConfig dict: got {type(d).__name__}")
        missing = [k for k in ("model", "planner", "train") if k not in d]
        if missing:
            raise ValueError(f"not a TDMPCConfig dict: no {missing} section")
        unknown = sorted(set(d) - {"model", "planner", "train"})
        if unknown:
            raise ValueError(f"not a TDMPCConfig dict: unknown sections {unknown}")
        if not isinstance(d["train"], Mapping):
            raise ValueError(f"train must be a dict, got {type(d['train']).__name__}")
        train = dict(d["train"])
        for name in ("std_schedule", "horizon_schedule"):
            if name not in train:
                raise ValueError(f"not a TDMPCConfig dict: train.{name} is missing")
            train[name] = _build(Schedule, train[name], f"train.{name}")
        if train.get("collect_planner") is not None:
            train["collect_planner"] = _build(PlannerConfig, train["collect_planner"], "train.collect_planner")
        try:
            return cls(
                model=_build(ModelConfig, d["model"], "model"),
                planner=_build(PlannerConfig, d["planner"], "planner"),
                train=_build(TrainConfig, train, "train"),
            )
        except TypeError as e:  # (the fields' types are checked above; kept for anything they miss)
            raise ValueError(f"not a TDMPCConfig dict: {e}") from e


def _build(kind, d: Any, where: str):
    """Construct dataclass ``kind`` from ``d`` (the section ``where`` of a config dict), turning JSON lists back
    into tuples, after checking every field's type against ``kind``'s annotations (``ValueError`` naming
    ``where.field``)."""
    if not isinstance(d, Mapping):
        raise ValueError(f"{where} must be a dict, got {type(d).__name__}")
    names = {f.name for f in dataclasses.fields(kind)}
    unknown = set(d) - names
    if unknown:
        raise ValueError(f"unknown {kind.__name__} fields in {where}: {sorted(unknown)}")
    values = {k: _tuples(v) for k, v in d.items()}
    check_field_types(kind, values, where)
    try:
        return kind(**values)
    except ValueError as e:  # a range the constructor checks: name the section
        raise ValueError(f"{where}: {e}") from e


def _tuples(v):
    """JSON lists back to (nested) tuples."""
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v
