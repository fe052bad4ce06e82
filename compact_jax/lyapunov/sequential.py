"""Wald's sequential probability ratio test of a success rate: the verdict's test, with stated error rates and power.

A verdict over episodes is a test of the controller's per-episode success rate ``p`` between

- ``H0: p ≤ p0`` (``p0 = 1 − risk``: not stable at the stated risk) and
- ``H1: p ≥ p1`` (``p1 = 1 − risk / 2``: stable with room to spare; ``(p0, p1)`` is the indifference zone).

After each episode the log-likelihood ratio gains ``ln(p1 / p0)`` for a success and ``ln((1 − p1) / (1 − p0))`` for a
failure; ``H1`` is accepted once it reaches ``ln((1 − β) / α)``, ``H0`` once it falls to ``ln(β / (1 − α))`` (Wald
1945; the method of statistical model checking in UPPAAL SMC and PRISM, Younes & Simmons 2002). A test that has not
decided after ``max_episodes`` accepts ``H1`` only with at most ``truncation_failures`` failures, the most that keep
the test's exact α (truncation included) at or below the stated one; otherwise ``H0``.

With ``p0 = 0.95``, ``p1 = 0.975``, ``α = β = 0.05``: 114 clean episodes accept, every failure costs ≈ 27 more,
five early failures reject. A fixed ``n = 100`` test ("≤ 1 failure") passes a 98 % controller 40 % of the time; this
one, truncated at 400, 91 % — ``operating_characteristic`` computes it exactly (dynamic programming over the failure
count, truncation included), and ``summary`` reports the test's exact α and β beside the stated ones.

Pure numpy; the closed loops that produce the outcomes live in ``search``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import numpy as np


@dataclasses.dataclass(frozen=True)
class SequentialTest:
    """Wald's SPRT of ``p ≤ p0`` against ``p ≥ p1`` with error rates ``alpha`` (accepting ``H1`` when ``p ≤ p0``) and
    ``beta`` (accepting ``H0`` when ``p ≥ p1``), truncated at ``max_episodes`` (module docstring)."""

    p0: float
    p1: float
    alpha: float = 0.05
    beta: float = 0.05
    max_episodes: int = 400

    def __post_init__(self):
        if not 0 < self.p0 < self.p1 < 1:
            raise ValueError(f"need 0 < p0 < p1 < 1, got p0={self.p0}, p1={self.p1}")
        if not (0 < self.alpha < 0.5 and 0 < self.beta < 0.5):
            raise ValueError(f"alpha and beta must be in (0, 0.5), got {self.alpha}, {self.beta}")
        if isinstance(self.max_episodes, bool) or int(self.max_episodes) != self.max_episodes \
                or self.max_episodes < self.episodes_to_accept():
            raise ValueError(f"max_episodes must be an integer >= {self.episodes_to_accept()} (the clean episodes "
                             f"that accept), got {self.max_episodes}")

    @classmethod
    def at_risk(cls, risk: float, alpha: float = 0.05, beta: float = 0.05, max_episodes: int = 400
                ) -> "SequentialTest":
        """``H0: p ≤ 1 − risk`` against ``H1: p ≥ 1 − risk / 2``."""
        return cls(1.0 - risk, 1.0 - risk / 2.0, alpha, beta, max_episodes)

    @property
    def success_step(self) -> float:
        return math.log(self.p1 / self.p0)

    @property
    def failure_step(self) -> float:
        return math.log((1.0 - self.p1) / (1.0 - self.p0))

    @property
    def upper(self) -> float:
        return math.log((1.0 - self.beta) / self.alpha)

    @property
    def lower(self) -> float:
        return math.log(self.beta / (1.0 - self.alpha))

    def episodes_to_accept(self) -> int:
        """Clean episodes (no failure) that accept ``H1``: 114 at p0 = 0.95, p1 = 0.975, α = β = 0.05."""
        return math.ceil(self.upper / self.success_step - 1e-12)

    def _accept_failures(self, n: int) -> int:
        """Most failures among ``n`` episodes with which the statistic has reached ``upper`` (−1: none)."""
        # s·n + f·(failure − success) ≥ upper  ⇔  f ≤ (s·n − upper) / (s − failure)
        s, fs = self.success_step, self.failure_step
        return math.floor((s * n - self.upper) / (s - fs) + 1e-12)

    @functools.cached_property
    def truncation_failures(self) -> int:
        """At ``max_episodes`` undecided: the most failures that still accept, chosen so that the exact
        P(accept | p = p0) stays ≤ ``alpha`` (−1: none accept there)."""
        accepted, alive = self._run(self.p0, -1)
        budget = self.alpha - accepted
        f, total = -1, 0.0
        while f + 1 < alive.size and total + alive[f + 1] <= budget + 1e-15:
            f += 1
            total += alive[f]
        return f

    def _run(self, p: float, truncation: int) -> tuple[float, np.ndarray]:
        """P(accept before ``max_episodes``) and the undecided failure distribution there, for a true rate ``p``
        (with ``truncation`` >= 0 the undecided ones with at most that many failures are accepted at the end, and
        the expected episodes are returned instead of the distribution)."""
        alive = np.zeros(self.max_episodes + 2)
        alive[0] = 1.0  # alive[f]: probability of being undecided with f failures
        accept, expected = 0.0, 0.0
        for n in range(1, self.max_episodes + 1):
            expected += alive.sum()
            nxt = p * alive
            nxt[1:] += (1 - p) * alive[:-1]
            hi, lo = self._accept_failures(n), self._reject_failures(n)
            if hi >= 0:
                accept += nxt[: hi + 1].sum()
                nxt[: hi + 1] = 0.0
            nxt[max(lo, 0):] = 0.0
            alive = nxt
        if truncation >= 0:
            return accept + float(alive[: truncation + 1].sum()), expected
        return accept, alive

    def _reject_failures(self, n: int) -> int:
        """Fewest failures among ``n`` episodes with which the statistic has fallen to ``lower``."""
        s, fs = self.success_step, self.failure_step
        return math.ceil((s * n - self.lower) / (s - fs) - 1e-12)

    def decide(self, outcomes) -> dict[str, Any]:
        """The test on a sequence of per-episode outcomes (True: success), in order: ``{"decision": "accept" |
        "reject" | None (undecided: more episodes would help), "n" (episodes used: up to the decision), "k"
        (successes among them), "log_lr"}``. Reaching ``max_episodes`` undecided rejects."""
        outcomes = np.asarray(outcomes, bool).ravel()
        s, fs = self.success_step, self.failure_step
        stat, k = 0.0, 0
        for i, ok in enumerate(outcomes[: self.max_episodes]):
            stat += s if ok else fs
            k += int(ok)
            if stat >= self.upper - 1e-12:
                return {"decision": "accept", "n": i + 1, "k": k, "log_lr": stat}
            if stat <= self.lower + 1e-12:
                return {"decision": "reject", "n": i + 1, "k": k, "log_lr": stat}
        n = min(outcomes.size, self.max_episodes)
        if n < self.max_episodes:
            return {"decision": None, "n": n, "k": k, "log_lr": stat}
        return {"decision": "accept" if n - k <= self.truncation_failures else "reject", "n": n, "k": k,
                "log_lr": stat}

    def can_still_accept(self, k: int, n: int) -> bool:
        """Whether ``k`` successes in ``n`` undecided episodes could still end in acceptance."""
        return n < self.max_episodes and (n - k <= max(self._accept_failures(self.max_episodes),
                                                       self.truncation_failures))

    def operating_characteristic(self, p: float) -> dict[str, float]:
        """Exactly, for a true rate ``p``: the probability that the test accepts, and the expected episodes it
        runs (dynamic programming over the failure count; truncation included)."""
        if not 0 <= p <= 1:
            raise ValueError(f"p must be in [0, 1], got {p}")
        accept, expected = self._run(p, max(self.truncation_failures, -1)) if self.truncation_failures >= 0 else \
            (self._run(p, -1)[0], self._run(p, 0)[1])
        return {"accept": float(accept), "expected_episodes": float(expected)}

    def summary(self) -> dict[str, Any]:
        """The test's settings and its exact error rates: ``alpha_exact`` = P(accept | p = p0), ``beta_exact`` =
        P(reject | p = p1), the power at 0.98 and 0.99, expected episodes at p = 1 and p1."""
        at = {p: self.operating_characteristic(p) for p in (self.p0, self.p1, 0.98, 0.99, 1.0)}
        return {"test": "SPRT", "p0": self.p0, "p1": self.p1, "alpha": self.alpha, "beta": self.beta,
                "max_episodes": int(self.max_episodes), "episodes_to_accept": self.episodes_to_accept(),
                "truncation_failures": self.truncation_failures,
                "alpha_exact": at[self.p0]["accept"], "beta_exact": 1.0 - at[self.p1]["accept"],
                "accept_at_0.98": at[0.98]["accept"], "accept_at_0.99": at[0.99]["accept"],
                "expected_episodes_at_1": at[1.0]["expected_episodes"],
                "expected_episodes_at_p1": at[self.p1]["expected_episodes"]}
