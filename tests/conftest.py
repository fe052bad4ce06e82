"""Session setup: one XLA compilation cache for the whole test session (per pytest-xdist worker).

Most of the suite's time is XLA compiling the closed loop (MJX physics, ``mjx.ray`` rendering, TOLD, V), and many
tests compile the same program at the same shapes through their own ``jax.jit`` (a CLI, then the test re-deriving
what it wrote). JAX's persistent cache, keyed by the compiled program, lets the second one load the first's
executable. It lives in a temporary folder of this session (each xdist worker imports this file and has its own),
so every session, CI's clean clone included, starts cold and nothing is left behind.
"""

from __future__ import annotations

import shutil
import tempfile

import jax

_CACHE_DIR = tempfile.mkdtemp(prefix="compact_jax_xla_cache_")


def pytest_configure(config):
    jax.config.update("jax_compilation_cache_dir", _CACHE_DIR)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def pytest_unconfigure(config):
    shutil.rmtree(_CACHE_DIR, ignore_errors=True)
