"""Environments: the MJX pendulum swing-up rendered to pixels."""

from compact_jax.envs.pendulum import PendulumConfig, PendulumSwingup, State

__all__ = ["PendulumConfig", "PendulumSwingup", "State"]
