"""Session setup: one XLA compilation cache for the whole test session, shared by the pytest-xdist workers.

Most of the suite's time is XLA compiling the closed loop (MJX physics, ``mjx.ray`` rendering, TOLD, V), and many
tests compile the same program at the same shapes through their own ``jax.jit`` (a CLI, then the test re-deriving
what it wrote; both workers compiling the shipped agent's loop). JAX's persistent cache, keyed by the compiled
program, lets the second one load the first's executable. It lives in a temporary folder of this session, made by
the controlling process before the workers start (they inherit its path through the environment), so every
session, CI's clean clone included, starts cold, and nothing is left behind. A partly written entry read by the
other worker is a cache miss (JAX warns and compiles), never a wrong program.
"""

from __future__ import annotations

import os
import shutil
import tempfile

import jax

_ENV = "COMPACT_JAX_TEST_XLA_CACHE"
_MIN_COMPILE_S = 0.1  # programs that compile faster are not worth a file


def pytest_configure(config):
    if not hasattr(config, "workerinput"):  # the controller (or a run without xdist): make the session's cache
        os.environ[_ENV] = tempfile.mkdtemp(prefix="compact_jax_xla_cache_")
        # JAX reads these at import: the commands the tests run in subprocesses share the cache too
        os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ[_ENV]
        os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(_MIN_COMPILE_S)
    jax.config.update("jax_compilation_cache_dir", os.environ[_ENV])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", _MIN_COMPILE_S)


def pytest_unconfigure(config):
    if not hasattr(config, "workerinput"):
        os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
        shutil.rmtree(os.environ.pop(_ENV, ""), ignore_errors=True)
