"""The search's population evaluation spread over the devices of a host, with the same numbers as on one device.

``in_blocks(evaluate, blocks)`` evaluates a population of ``P`` controllers as ``blocks`` equal blocks of
``b = ceil(P / blocks)`` controllers (the last padded with copies of the last controller, whose results are
dropped): on ``n`` devices ``m = gcd(blocks, n)`` blocks at once, one per device, on one device one block after
another. Every device runs the same single-device program of one block (``evaluate`` traced once, its closed-over
arrays — the dense params, V, the episode keys — lifted into arguments and placed on each device with
``jax.sharding.SingleDeviceSharding``, compiled for each device in parallel threads, dispatched asynchronously so
the devices run at once), so a controller's numbers are bitwise those of one device evaluating the same block.

Why blocks, and why not ``shard_map``: XLA's kernels round differently at different batch sizes (on a 2-core CPU
the encoder's latent moved by 3e-8 and V along one episode by 1e-5 between a batch of 4 and one of 2), and
programs compiled for several devices round differently from the one-device program (``shard_map`` and ``pmap`` on
two XLA:CPU devices: the hinge angle of one planner episode differed by 2e-6 rad from step 42 on, with identical
blocks); a closed loop can amplify either. A controller's numbers depend on the shape of its block, never on the
other controllers in it, so padding changes nothing, and a search gives the same numbers on 1 device and on N when
it evaluates the same blocks: ``blocks`` is a search setting (``SearchConfig.blocks``, default 1: the population at
once, as before; ``--blocks N`` on N devices puts one block on each, and the same flag on one device reproduces
that run exactly).

``evaluate`` is any ``Evaluator`` (``evaluate.make_evaluator``, ``latency.with_predicted_latency``, ...): a
function of coefficients ``(P, n_groups)`` whose outputs all have the leading axis ``P``; the blocked evaluator
returns them as numpy arrays.
"""

from __future__ import annotations

import math
import weakref
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import SingleDeviceSharding

from compact_jax.search.evaluate import Evaluator


def block_size(population: int, blocks: int) -> int:
    """Controllers per block: ``ceil(population / blocks)``."""
    if population < 1 or blocks < 1:
        raise ValueError(f"population and blocks must be >= 1, got {population}, {blocks}")
    return -(-population // blocks)


# evaluate -> {(devices, block shape): programs}: every blocked wrapper of one evaluator shares its compilations
_COMPILED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


class _PerDevice:
    """``evaluate`` of one block, as one single-device program compiled for each of ``devices``."""

    def __init__(self, evaluate: Evaluator, devices):
        self.evaluate, self.devices = evaluate, list(devices)
        self.compiled = _COMPILED.setdefault(evaluate, {})

    def _compile(self, example: jax.Array):
        closed, shapes = jax.make_jaxpr(self.evaluate, return_shape=True)(example)
        tree = jax.tree.structure(shapes)

        def block(c, *consts):
            return jax.tree.unflatten(tree, jax.core.eval_jaxpr(closed.jaxpr, consts, c))

        placed = [jax.device_put((example, list(closed.consts)), SingleDeviceSharding(d)) for d in self.devices]
        program = jax.jit(block)
        with ThreadPoolExecutor(len(self.devices)) as pool:  # XLA compiles without the GIL
            compiled = list(pool.map(lambda args: program.lower(args[0], *args[1]).compile(), placed))
        return compiled, [consts for _, consts in placed]

    def __call__(self, blocks: list[jax.Array]) -> list:
        """The outputs of each block in ``blocks`` (at most one per device), computed at once."""
        key = (tuple(self.devices), blocks[0].shape)
        if key not in self.compiled:
            self.compiled[key] = self._compile(blocks[0])
        compiled, consts = self.compiled[key]
        running = [compiled[i](jax.device_put(c, SingleDeviceSharding(self.devices[i])), *consts[i])
                   for i, c in enumerate(blocks)]  # asynchronous dispatch: the devices run together
        return jax.device_get(running)


def in_blocks(evaluate: Evaluator, blocks: int = 1, devices=None) -> Evaluator:
    """``evaluate`` over ``blocks`` equal blocks of the population, ``gcd(blocks, len(devices))`` at a time, one per
    device (default ``jax.devices()``); ``blocks = 1`` returns ``evaluate`` itself."""
    if blocks < 1:
        raise ValueError(f"blocks must be >= 1, got {blocks}")
    if blocks == 1:
        return evaluate
    devices = list(jax.devices() if devices is None else devices)
    at_once = math.gcd(blocks, len(devices))
    per_device = _PerDevice(evaluate, devices[:at_once])

    def evaluate_in_blocks(c: jax.Array) -> dict:
        c = np.asarray(c, np.float32)
        population = c.shape[0]
        b = block_size(population, blocks)
        if b * blocks > population:  # copies of the last controller; a row's result never depends on the others
            c = np.concatenate([c, np.repeat(c[-1:], b * blocks - population, axis=0)])
        parts = []
        for first in range(0, blocks, at_once):
            parts += per_device([jnp.asarray(c[(first + i) * b:(first + i + 1) * b]) for i in range(at_once)])
        return jax.tree.map(lambda *xs: np.concatenate(xs)[:population], *parts)

    return evaluate_in_blocks
