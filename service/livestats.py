"""Rates and latency quantiles of one service instance from its own Prometheus metrics (no Prometheus server).

:class:`LiveStats` feeds the demo page's live panel (``GET /demo/stats``); :func:`histogram_quantile`
(interpolated within a bucket, as Prometheus' ``histogram_quantile`` does) and :func:`quantile_bucket`
(the bucket's upper bound: what the histogram proves) are the one estimator of the project: the
benchmarks (``bench/soak.py``) read a server's ``/metrics`` with :func:`buckets_from_metrics_text`
and use the same functions.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from service.metrics import Metrics

#: The grasp-detection calls the live panel counts: (protocol, method label of ``grasp_request_duration_seconds``).
DETECT_METHODS = frozenset(
    {
        ("http", "POST /v1/grasp"),
        ("http", "POST /v1/grasp/render"),
        ("grpc", "Detect"),
        ("grpc", "StreamDetect.frame"),
    }
)
_OK_STATUS = frozenset({"200", "OK"})


@dataclass(frozen=True)
class Snapshot:
    """Cumulative counters of one instance at time ``t`` (``time.monotonic()``)."""

    t: float
    requests: float
    errors: float
    #: cumulative request counts at each upper bound of :attr:`bounds` (the last bound is +inf)
    buckets: tuple[float, ...]
    bounds: tuple[float, ...]
    batches: float
    batch_items: float
    rejected: float
    queue_depth: float


def take_snapshot(metrics: Metrics, now: float | None = None) -> Snapshot:
    """Read the detection requests' latency histogram, the batch-size histogram and the queue gauge."""
    requests = errors = 0.0
    per_bound: dict[float, float] = {}
    for family in metrics.request_duration.collect():
        for s in family.samples:
            key = (s.labels.get("protocol", ""), s.labels.get("method", ""))
            if key not in DETECT_METHODS:
                continue
            if s.name.endswith("_bucket"):
                le = float(s.labels["le"])
                per_bound[le] = per_bound.get(le, 0.0) + s.value
            elif s.name.endswith("_count"):
                requests += s.value
                if s.labels.get("status") not in _OK_STATUS:
                    errors += s.value
    batches = items = 0.0
    for family in metrics.batch_size.collect():
        for s in family.samples:
            if s.name.endswith("_count"):
                batches += s.value
            elif s.name.endswith("_sum"):
                items += s.value
    rejected = sum(s.value for f in metrics.rejected.collect() for s in f.samples if s.name.endswith("_total"))
    queue = sum(s.value for f in metrics.queue_depth.collect() for s in f.samples)
    bounds = tuple(sorted(per_bound))
    return Snapshot(
        t=time.monotonic() if now is None else now,
        requests=requests,
        errors=errors,
        buckets=tuple(per_bound[b] for b in bounds),
        bounds=bounds,
        batches=batches,
        batch_items=items,
        rejected=rejected,
        queue_depth=queue,
    )


def quantile_bucket(q: float, bounds: Sequence[float], cumulative: Sequence[float]) -> float | None:
    """Upper bound of the bucket that holds quantile ``q`` of a cumulative histogram (``None`` when empty).

    What a histogram proves: the quantile is at most this (``inf`` when it falls in the ``+Inf`` bucket).
    """
    if not cumulative or cumulative[-1] <= 0:
        return None
    rank = q * cumulative[-1]
    return next(b for b, c in zip(bounds, cumulative, strict=True) if c >= rank)


def histogram_quantile(q: float, bounds: Sequence[float], cumulative: Sequence[float]) -> float | None:
    """Quantile ``q`` of a cumulative histogram, interpolated linearly within its bucket (as Prometheus does).

    ``None`` when the histogram is empty; the largest finite bound when the
    quantile falls in the ``+Inf`` bucket.
    """
    if not cumulative or cumulative[-1] <= 0:
        return None
    rank = q * cumulative[-1]
    prev_count, prev_bound = 0.0, 0.0
    for bound, count in zip(bounds, cumulative, strict=True):
        if count >= rank and count > prev_count:
            if math.isinf(bound):
                return prev_bound
            return prev_bound + (bound - prev_bound) * (rank - prev_count) / (count - prev_count)
        prev_count, prev_bound = count, bound
    return prev_bound


def _rate(a: float, b: float, dt: float) -> float:
    return max(0.0, b - a) / dt


def compare(old: Snapshot | None, new: Snapshot) -> dict[str, Any]:
    """What happened between two snapshots: the body of ``GET /demo/stats`` (rates ``None`` without ``old``)."""
    out: dict[str, Any] = {
        "interval_s": None,
        "requests_per_s": None,
        "errors_per_s": None,
        "rejected_per_s": None,
        "latency_ms": {"p50": None, "p99": None},
        "mean_batch_size": None,
        "batches_per_s": None,
        "queue_depth": int(new.queue_depth),
        "totals": {"requests": int(new.requests), "errors": int(new.errors), "batches": int(new.batches)},
    }
    if old is None or new.t <= old.t:
        return out
    dt = new.t - old.t
    out["interval_s"] = round(dt, 3)
    out["requests_per_s"] = _rate(old.requests, new.requests, dt)
    out["errors_per_s"] = _rate(old.errors, new.errors, dt)
    out["rejected_per_s"] = _rate(old.rejected, new.rejected, dt)
    out["batches_per_s"] = _rate(old.batches, new.batches, dt)
    old_by_bound = dict(zip(old.bounds, old.buckets, strict=True))
    delta = [max(0.0, c - old_by_bound.get(b, 0.0)) for b, c in zip(new.bounds, new.buckets, strict=True)]
    for name, q in (("p50", 0.5), ("p99", 0.99)):
        v = histogram_quantile(q, new.bounds, delta)
        out["latency_ms"][name] = None if v is None else round(v * 1000.0, 3)
    d_batches = new.batches - old.batches
    if d_batches > 0:
        out["mean_batch_size"] = (new.batch_items - old.batch_items) / d_batches
    return out


class LiveStats:
    """Rates over a sliding window, from snapshots taken when asked (no background task).

    Every :meth:`report` records a snapshot and compares it with the newest
    one at least ``0.8 * window`` seconds old (the oldest kept, if none is),
    so a page polling once a second sees the last second; the ``interval_s``
    it reports is the exact span the rates are over.
    """

    def __init__(self, metrics: Metrics, horizon_s: float = 60.0, max_snapshots: int = 2048) -> None:
        self.metrics = metrics
        self.horizon_s = horizon_s
        self._snaps: deque[Snapshot] = deque(maxlen=max_snapshots)

    def report(self, window_s: float = 1.0, now: float | None = None) -> dict[str, Any]:
        new = take_snapshot(self.metrics, now)
        while self._snaps and new.t - self._snaps[0].t > self.horizon_s:
            self._snaps.popleft()
        base = _baseline(self._snaps, new.t - 0.8 * window_s)
        self._snaps.append(new)
        return compare(base, new)


def _baseline(snaps: Iterable[Snapshot], not_after: float) -> Snapshot | None:
    best: Snapshot | None = None
    first: Snapshot | None = None
    for s in snaps:
        first = first or s
        if s.t <= not_after:
            best = s
    return best or first


def buckets_from_metrics_text(
    text: str, methods: Iterable[str], status: str | None = None, name: str = "grasp_request_duration_seconds"
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``(bounds, cumulative counts)`` of histogram ``name`` in a ``/metrics`` text, summed over ``methods``
    (and one ``status`` if given), for :func:`histogram_quantile` and :func:`quantile_bucket`."""
    from prometheus_client.parser import text_string_to_metric_families

    wanted = set(methods)
    per_bound: dict[float, float] = {}
    for fam in text_string_to_metric_families(text):
        if fam.name != name:
            continue
        for s in fam.samples:
            if not s.name.endswith("_bucket") or s.labels.get("method") not in wanted:
                continue
            if status is not None and s.labels.get("status") != status:
                continue
            le = float(s.labels["le"])
            per_bound[le] = per_bound.get(le, 0.0) + s.value
    bounds = tuple(sorted(per_bound))
    return bounds, tuple(per_bound[b] for b in bounds)
