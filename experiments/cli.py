"""The skeleton of every command in ``experiments/`` and ``benchmarks/``: shared flags, one way to fail.

    def build_parser() -> argparse.ArgumentParser:
        p = cli.parser("python -m experiments.evaluate", __doc__)
        cli.add_out(p, "folder for results.json")
        cli.add_seed(p)
        cli.add_checkpoint(p)
        ...
        return p

    def run(args) -> dict:                    # the work; raises ValueError / FileNotFoundError for bad input
        ...

    main = cli.command(build_parser, run)     # main(argv=None) -> run's result

How a command fails: bad input — a flag argparse refuses, a missing or corrupt checkpoint, an ``--out`` that cannot
be a folder — prints exactly one line ``error: ...`` on stderr and exits with status 2 (``CLIError``, a
``SystemExit``), with no traceback and nothing written. ``main`` proves ``--out`` creatable before calling ``run``
(``check_out``: it creates the folder and a probe file in it, then removes what it made); ``run`` checks the rest of
its input before any expensive work and only then creates ``--out`` (``out_dir``). Numeric flags have documented
ranges (the ``*_MAX`` bounds below: values beyond them are impossible or would not fit memory). A command
that ran but whose result misses its expectation exits with status 1 (e.g. a search that found nothing feasible).
``main`` stamps ``args.started`` (``time.perf_counter()``) before ``run``: a ``--time-budget`` counts from there. A
command that stops at its ``--time-budget`` raises ``Unfinished``: ``main`` prints its message and returns its
result with exit status 0, nothing but the checkpoint written; the same command with ``--resume`` continues.

Paths written into ``results.json`` go through ``display_path``: relative to the working directory when inside it.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from compact_jax.envs import PendulumConfig, PendulumSwingup
from compact_jax.envs.pendulum import INTEGRATORS
from compact_jax.pruning import COMPENSATIONS
from compact_jax.search.finetune import FinetuneConfig
from compact_jax.pruning.compensation import DEFAULT_RIDGE
from compact_jax.pruning.importance import DATA_METHODS
from compact_jax.io import Unfinished, display_path, ensure_out_dir  # noqa: F401 (the CLIs' names)
from compact_jax.tdmpc import checkpoint as agent_checkpoint

EXIT_BAD_INPUT = 2


class CLIError(SystemExit):
    """Bad input: exits with status 2; ``str()`` is the message (already printed as ``error: ...``)."""

    def __init__(self, message: str):
        super().__init__(EXIT_BAD_INPUT)
        self.message = message

    def __str__(self) -> str:
        return self.message


def fail(message: str) -> CLIError:
    """Print ``error: message`` on stderr and return the ``CLIError`` to raise."""
    print(f"error: {message}", file=sys.stderr, flush=True)
    return CLIError(message)


class Parser(argparse.ArgumentParser):
    """``argparse`` whose usage errors are one ``error: ...`` line (status 2), like every other bad input."""

    def error(self, message: str):
        raise fail(message)


def parser(prog: str, doc: str | None) -> Parser:
    return Parser(prog=prog, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)


def main(run: Callable[[argparse.Namespace], Any], p: argparse.ArgumentParser, argv: list[str] | None = None):
    """Parse ``argv``, check ``--out``, then ``run(args)``; bad input anywhere becomes ``error: ...`` + status 2."""
    args = p.parse_args(argv)
    args.started = time.perf_counter()  # what a --time-budget counts from
    try:
        check_out(args.out)
        return run(args)
    except Unfinished as e:
        print(e.message, flush=True)
        return e.result
    except (ValueError, OSError) as e:  # OSError: FileNotFoundError, NotADirectoryError, PermissionError, ...
        raise fail(str(e)) from None


def elapsed(args) -> str:
    """``m:ss`` since the command started (``args.started``), for progress lines."""
    seconds = int(time.perf_counter() - getattr(args, "started", time.perf_counter()))
    return f"{seconds // 60}:{seconds % 60:02d}"


def command(build_parser: Callable[[], argparse.ArgumentParser], run: Callable[[argparse.Namespace], Any]):
    """A command's ``main(argv=None)``: ``main(run, build_parser(), argv)``."""

    def command_main(argv: list[str] | None = None):
        return main(run, build_parser(), argv)

    command_main.__doc__ = f"Parse ``argv`` and ``{run.__module__}.run`` it; bad input exits with ``error: ...``."
    return command_main


# -- shared flags ------------------------------------------------------------------------------------------------
def add_out(p: argparse.ArgumentParser, help: str) -> None:
    p.add_argument("--out", required=True, help=f"output folder (required): {help}")


SEED_MAX = 2**32 - 1  # jax.random.PRNGKey without x64 keeps 32 bits (2**32 is seed 0's key); >= 2**63 overflows

# The upper bounds of the numeric flags the commands share, in one place (each flag's --help says its range). Above
# one a value is impossible or would not fit memory:
POPULATION_MAX = 65_536  # CMA-ES controllers per generation: every one is a closed loop held at once (in --blocks)
ROUND_KEPT_MAX = 1_000_000  # a multiple of kept units (TOLD's widest layer has 512; the groups check it once loaded)
STD_INIT_MAX = 10.0  # CMA-ES's first step in sample units: c = c_max (1 + sin x) / 2 repeats every 2 pi
LEARNING_RATE_MAX = 1.0  # Adam moves every parameter by about the rate a step: above 1 nothing is learnt
VERIFY_EPISODES_MAX = 100_000  # fresh verdict episodes one sequential test may run
BATCH_SIZE_MAX = 65_536  # observations per distillation step (28 x 28 x 9 frames: 1.8 GB of float32 at the bound)
EPISODES_MAX = 100_000  # episodes of one batch of closed loops (an evaluation, a compared results.json)


def add_seed(p: argparse.ArgumentParser, default: int = 0, help: str = "PRNG seed") -> None:
    """``--seed``, refused outside [0, ``SEED_MAX``] (where distinct seeds give distinct PRNG keys)."""
    p.add_argument("--seed", type=prng_seed, default=default, help=f"{help} (default {default})")


def add_no_progress(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")


def add_checkpoint(p: argparse.ArgumentParser, help: str = "TD-MPC agent checkpoint folder (default: the shipped agent)"
                   ) -> None:
    p.add_argument("--checkpoint", default=None, help=help)


def add_integrator(p: argparse.ArgumentParser, agent: bool, help: str | None = None) -> None:
    """``--integrator``: with an agent, only a check (an agent runs in the env it was trained on); without one, the
    env dynamics (default euler). ``help`` replaces the text for a command that is both."""
    if help is None and agent:
        help = ("env dynamics; an agent runs in the env it was trained on, so this is refused when it differs from "
                "the checkpoint's (default: the checkpoint's)")
    elif help is None:
        help = "env dynamics: euler (MuJoCo's, as dm_control; default) or rk4"
    p.add_argument("--integrator", choices=tuple(INTEGRATORS), default=None, help=help)


def add_positive(p: argparse.ArgumentParser, flag: str, default, help: str, *, minimum: int = 1,
                 maximum=None, nargs: str | None = None, kind=int) -> None:
    """A numeric flag refused (as bad input, before any work) below ``minimum`` or above ``maximum``
    (``number``)."""
    p.add_argument(flag, type=number(kind, minimum=minimum, maximum=maximum), default=default, nargs=nargs, help=help)


# -- numeric argparse types: bad values (nan and inf too) are refused as bad input, before any work ------------
def number(kind: Callable[[str], Any] = float, *, minimum=None, above=None, maximum=None) -> Callable[[str], Any]:
    """The argparse type of a numeric flag: ``kind(text)``, finite, and ``>= minimum``, ``> above``, ``<= maximum``
    (each where given); anything else is ``error: argument --flag: ...``."""
    low = f"[{minimum}" if minimum is not None else None if above is None else f"({above}"
    if low is not None and maximum is not None:
        wanted = f"in {low}, {maximum}]"
    elif low is not None:
        wanted = f">= {minimum}" if minimum is not None else f"> {above}"
    else:
        wanted = f"<= {maximum}"

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"takes {'an integer' if kind is int else 'a number'}, got {text!r}"
                                             ) from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
        if ((minimum is not None and not value >= minimum) or (above is not None and not value > above)
                or (maximum is not None and not value <= maximum)):
            raise argparse.ArgumentTypeError(f"must be {wanted}, got {text}")
        return value

    return parse


finite_float = number(float)  # any finite float
positive_float = number(float, above=0)  # > 0: a learning rate, a time budget, a step size
non_negative_float = number(float, minimum=0)  # >= 0: a ridge, a tolerance, a weight
fraction = number(float, minimum=0, maximum=1)  # in [0, 1]: a sparsity, a coefficient
prng_seed = number(int, minimum=0, maximum=SEED_MAX)  # the type of --seed (add_seed)


def percentages(flag: str) -> Callable[[str], list[float]]:
    """The argparse type of ``flag``: comma-separated percentages in [0, 100) as fractions."""

    def parse(text: str) -> list[float]:
        try:
            values = [float(v) / 100.0 for v in text.split(",") if v.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag} takes comma-separated percentages, got {text!r}") from None
        if not values or not all(0.0 <= v < 1.0 for v in values):
            raise argparse.ArgumentTypeError(f"{flag} percentages must be in [0, 100), got {text!r}")
        return values

    return parse


# -- checks and paths --------------------------------------------------------------------------------------------
def check_out(path: str | os.PathLike) -> Path:
    """``--out`` can be (or already is) a folder a file can be written in, proven by doing it before any work: the
    missing folders up to it are created, a probe file is written in it and removed, and the folders the probe made
    are removed again (so input refused later still leaves nothing; ``out_dir`` creates it for good). ``os.access``
    is not asked: as root it says yes where nothing can be created (``/proc``)."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {str(out)!r} exists and is not a directory")
    existed = out.is_dir()
    if not existed:
        parent = out.absolute().parent
        while not parent.exists() and not parent.is_symlink():
            parent = parent.parent
        if not parent.is_dir():
            raise NotADirectoryError(f"--out {str(out)!r} cannot be created: {parent} is not a directory")
    made: list[Path] = []
    try:
        missing, folder = [], out.absolute()
        while not folder.exists() and not folder.is_symlink():
            missing.append(folder)
            folder = folder.parent
        for folder in reversed(missing):
            folder.mkdir()
            made.append(folder)
        fd, probe = tempfile.mkstemp(dir=out, prefix=".out-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        reason = e.strerror or type(e).__name__
        if existed:
            raise PermissionError(f"--out {str(out)!r} is not writable: a file cannot be created in it ({reason})"
                                  ) from None
        raise OSError(f"--out {str(out)!r} cannot be created ({reason})") from None
    finally:
        for folder in reversed(made):
            try:
                folder.rmdir()
            except OSError:
                pass
    return out


def out_dir(args: argparse.Namespace) -> Path:
    """``--out``, created (call it once the input is checked, before the first write)."""
    return ensure_out_dir(args.out)


def checkpoint_path(args: argparse.Namespace) -> Path:
    """``--checkpoint``, or the shipped agent."""
    return agent_checkpoint.default_checkpoint_path() if args.checkpoint is None else Path(args.checkpoint)


def agent_env(args: argparse.Namespace) -> PendulumSwingup:
    """The env the agent of ``--checkpoint`` was trained on; a different ``--integrator`` is refused."""
    path = checkpoint_path(args)
    env = agent_checkpoint.agent_env(path)
    if args.integrator is not None and args.integrator != env.config.integrator:
        raise ValueError(f"--integrator {args.integrator}: the agent {display_path(path)} was trained with the "
                         f"{env.config.integrator} integrator and runs only in that env (drop --integrator)")
    return env


def free_env(args: argparse.Namespace) -> PendulumSwingup:
    """The env of an agent-free command: ``--integrator`` (default euler)."""
    return PendulumSwingup(PendulumConfig(integrator=args.integrator or "euler"))


SEARCH_IMPORTANCE = ("l2", "l1") + DATA_METHODS  # taylor needs a loss the search does not have


def add_pruning_args(p: argparse.ArgumentParser) -> None:
    """How a controller is pruned (every CLI that prunes the way the search does): ``--importance``,
    ``--compensation``, ``--ridge``, ``--calibration-episodes``."""
    p.add_argument("--importance", choices=SEARCH_IMPORTANCE, default="obs",
                   help="unit importance that orders pruning within a group: obs (default: the output error each "
                        "removal leaves after the least-squares refit, greedy OBS on calibration data), activation, "
                        "variance (data-driven) or l2, l1 (dense weights)")
    p.add_argument("--compensation", choices=COMPENSATIONS, default="lstsq",
                   help="what the layers reading a removed unit do: lstsq (default: refit their kept weights and "
                        "bias by ridge least squares on calibration data, per candidate), mean (fold the unit's mean "
                        "into the bias) or none (zero it)")
    p.add_argument("--ridge", type=non_negative_float, default=DEFAULT_RIDGE,
                   help=f"ridge of the lstsq refit, relative to the mean input variance (default {DEFAULT_RIDGE})")
    add_positive(p, "--calibration-episodes", 32,
                     "dense closed-loop episodes whose states calibrate compensation and importance (default 32)")


FINETUNE_FLAGS = ("--finetune-batch-size", "--finetune-lr", "--finetune-collect-every")


def add_finetune_args(p, needs: str | None = None) -> None:
    """The fine-tuning flags shared by ``experiments.finetune`` and the searches, where they need ``needs``
    (``--finetune-steps > 0``: ``check_finetune_args``). Not given, they are ``None`` and ``finetune_config`` takes
    ``FinetuneConfig``'s."""
    also = "" if needs is None else f"; needs {needs}"
    p.add_argument("--finetune-batch-size", type=number(int, minimum=1, maximum=BATCH_SIZE_MAX), default=None,
                   help=f"observations per distillation step, in [1, {BATCH_SIZE_MAX}] (default "
                        f"{FinetuneConfig.batch_size}{also})")
    p.add_argument("--finetune-lr", type=number(float, above=0, maximum=LEARNING_RATE_MAX), default=None,
                   help=f"Adam learning rate of the distillation, in (0, {LEARNING_RATE_MAX:g}] (default "
                        f"{FinetuneConfig.learning_rate}{also})")
    p.add_argument("--finetune-collect-every", type=number(int, minimum=1), default=None,
                   help="distillation steps between DAgger collections of the pruned controller's episodes, >= 1 "
                        f"(default {FinetuneConfig.collect_every}{also})")


def check_finetune_args(args, steps_flag: str = "--finetune-steps") -> None:
    """Refuse the fine-tuning flags when ``steps_flag`` is 0 (no fine-tuning: they would do nothing)."""
    given = [flag for flag in FINETUNE_FLAGS if getattr(args, flag[2:].replace("-", "_")) is not None]
    if given and getattr(args, steps_flag[2:].replace("-", "_")) == 0:
        raise ValueError(f"{', '.join(given)} only act with {steps_flag} > 0 (no fine-tuning without it)")


def finetune_config(args, steps: int) -> FinetuneConfig:
    def flag(name, default):
        value = getattr(args, name)
        return default if value is None else value

    try:
        return FinetuneConfig(steps=steps, batch_size=flag("finetune_batch_size", FinetuneConfig.batch_size),
                              learning_rate=flag("finetune_lr", FinetuneConfig.learning_rate),
                              collect_every=min(flag("finetune_collect_every", FinetuneConfig.collect_every), steps))
    except ValueError as e:
        raise ValueError(f"fine-tuning: {e}") from None
