"""Per-source rate limits: a token bucket for every MAVLink source system (sysid 0..255).

A source may send ``rate_per_s`` messages a second on average and ``burst`` at
once; what it sends beyond that is refused (the caller counts it). The buckets
run on the caller's clock, so in lock-step they run on simulated time and a run
stays deterministic. A whole batch is judged in a few array operations, as if
its messages came one at a time in arrival order.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["SourceBuckets"]

_SOURCES = 256


class SourceBuckets:
    """One token bucket per sysid.

    Args:
        rate_per_s: tokens added per second [1/s].
        burst: bucket size (tokens a silent source starts with).
    """

    def __init__(self, rate_per_s: float, burst: float) -> None:
        if not (rate_per_s > 0 and burst >= 1):
            raise ValueError("rate_per_s must be > 0 and burst >= 1")
        self.rate_per_s = float(rate_per_s)
        self.burst = float(burst)
        self._tokens = np.full(_SOURCES, self.burst)
        self._at_s: float | None = None

    def _refill(self, now_s: float) -> None:
        if self._at_s is not None and now_s > self._at_s:
            np.minimum(self._tokens + (now_s - self._at_s) * self.rate_per_s, self.burst, out=self._tokens)
        if self._at_s is None or now_s > self._at_s:
            self._at_s = now_s

    def take(self, sysid: NDArray[np.int64], now_s: float) -> NDArray[np.bool_]:
        """Which of a batch of messages (their sysids in 0..255, in arrival order) may pass."""
        self._refill(now_s)
        if len(sysid) == 0:
            return np.zeros(0, dtype=bool)
        counts = np.bincount(sysid, minlength=_SOURCES)
        whole = np.floor(self._tokens)
        if (counts <= whole).all():  # the usual case: nobody over its budget
            self._tokens -= counts
            return np.ones(len(sysid), dtype=bool)
        order = np.argsort(sysid, kind="stable")
        s = sysid[order]
        start = np.flatnonzero(np.r_[True, s[1:] != s[:-1]])
        rank = np.empty(len(sysid), dtype=np.int64)
        rank[order] = np.arange(len(sysid)) - np.repeat(start, np.diff(np.r_[start, len(sysid)]))
        self._tokens -= np.minimum(counts, whole)
        return rank < whole[sysid]

    def take_one(self, sysid: int, now_s: float) -> bool:
        """Whether one message from ``sysid`` may pass."""
        self._refill(now_s)
        if not 0 <= sysid < _SOURCES or self._tokens[sysid] < 1:
            return False
        self._tokens[sysid] -= 1
        return True
