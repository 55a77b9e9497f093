"""Retries with exponential backoff and full jitter, bounded by the call's deadline.

Only ``UNAVAILABLE`` is retried (the server is not there yet, or restarting):
retrying an overloaded server (``RESOURCE_EXHAUSTED``) or a passed deadline
only adds load where there is none to spare, and bad input stays bad.
"""

from __future__ import annotations

import random
import time
from dataclasses import dataclass


@dataclass(frozen=True)
class RetryPolicy:
    """``max_attempts`` tries in all; the n-th wait is uniform in ``[0, min(max_backoff, initial * multiplier**n)]``."""

    max_attempts: int = 5
    initial_backoff_s: float = 0.05
    max_backoff_s: float = 2.0
    multiplier: float = 2.0

    def __post_init__(self) -> None:
        if self.max_attempts < 1:
            raise ValueError("max_attempts must be at least 1")

    def backoff(self, attempt: int, rng: random.Random | None = None) -> float:
        """Seconds to wait after failed attempt number ``attempt`` (0-based). Full jitter: clients that
        failed together do not come back together."""
        cap = min(self.max_backoff_s, self.initial_backoff_s * self.multiplier**attempt)
        return (rng or random).uniform(0.0, cap)


NO_RETRY = RetryPolicy(max_attempts=1)


class Deadline:
    """An absolute deadline on the monotonic clock (``None``: no deadline)."""

    def __init__(self, timeout_s: float | None) -> None:
        self.timeout_s = timeout_s
        self.at = None if timeout_s is None else time.monotonic() + timeout_s

    def remaining(self) -> float | None:
        return None if self.at is None else self.at - time.monotonic()

    def expired(self) -> bool:
        r = self.remaining()
        return r is not None and r <= 0

    def clamp(self, seconds: float) -> float:
        """``seconds`` cut to what is left of the deadline (never below 0)."""
        r = self.remaining()
        return max(0.0, seconds if r is None else min(seconds, r))
