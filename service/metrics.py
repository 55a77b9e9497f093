"""Prometheus metrics of one service instance, in their own registry (several servers can share a process).

``GET /metrics`` serves :meth:`Metrics.render`. Names:

* ``grasp_request_duration_seconds{protocol, method, status}`` histogram; ``method`` is the RPC for gRPC
  (``Detect``, ``StreamDetect.frame``) and the HTTP method and route template for HTTP (``POST /v1/grasp``, also
  for requests refused before routing; ``POST unmatched`` for paths no route knows);
* ``grasp_stage_duration_seconds{stage}`` histogram, stages ``decode``,
  ``preprocess``, ``queue_wait``, ``inference``, ``postprocess`` and ``handoff`` (waits for a pool
  thread and for the event loop: all in ``timing_ms``), and what ``timing_ms`` cannot hold: ``receive``
  (reading the HTTP body), ``parse`` (multipart, JSON or protobuf parsing) and ``encode`` (the answer's
  JSON or protobuf);
* ``grasp_batch_size`` histogram of the batches run;
* ``grasp_queue_depth`` gauge of requests waiting for inference;
* ``grasp_inflight_requests`` gauge of requests anywhere in the pipeline;
* ``grasp_http_body_bytes`` gauge of HTTP body bytes reserved (:mod:`service.limits`);
* ``grasp_grpc_inflight_bytes`` gauge of gRPC request bytes held (reserved, :class:`service.limits.ByteBudget`);
* ``grasp_rejected_requests_total{reason}`` counter (``queue_full``,
  ``deadline``, ``bad_input``, ``too_large``, ``not_ready``, ``body_budget``, ``grpc_budget``, ...);
* ``grasp_stream_skipped_frames_total`` counter (freshest-frame streams);
* ``grasp_model_info{name, version, head, precision, path}``;
* ``grasp_execution_providers_info{providers}``: the onnxruntime providers the serving session runs on, in
  order, comma-separated (read at each scrape, so a reload shows at once).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info, generate_latest
from prometheus_client.core import InfoMetricFamily, Metric
from prometheus_client.exposition import CONTENT_TYPE_LATEST
from prometheus_client.registry import Collector

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.05, 0.075, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0)
BATCH_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64, 128)
STAGES = ("decode", "preprocess", "queue_wait", "inference", "postprocess", "handoff", "receive", "parse", "encode")

CONTENT_TYPE = CONTENT_TYPE_LATEST


class Metrics:
    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = registry or CollectorRegistry()
        r = self.registry
        self.request_duration = Histogram(
            "grasp_request_duration_seconds",
            "Request duration by protocol, method and status",
            ("protocol", "method", "status"),
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.stage_duration = Histogram(
            "grasp_stage_duration_seconds",
            "Duration of each pipeline stage per request",
            ("stage",),
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.batch_size = Histogram(
            "grasp_batch_size", "Requests per inference batch", buckets=BATCH_BUCKETS, registry=r
        )
        self.queue_depth = Gauge("grasp_queue_depth", "Requests waiting for inference", registry=r)
        self.inflight = Gauge(
            "grasp_inflight_requests", "Requests admitted to the pipeline, not yet answered", registry=r
        )
        self.body_bytes = Gauge(
            "grasp_http_body_bytes", "Bytes of HTTP request bodies being received or held (reserved)", registry=r
        )
        self.grpc_bytes = Gauge(
            "grasp_grpc_inflight_bytes", "Bytes of gRPC request messages held (reserved)", registry=r
        )
        self.rejected = Counter("grasp_rejected_requests", "Requests rejected, by reason", ("reason",), registry=r)
        self.skipped_frames = Counter(
            "grasp_stream_skipped_frames", "Stale stream frames skipped in freshest-frame mode", registry=r
        )
        self.model_info = Info("grasp_model", "The loaded model", registry=r)
        # Pre-create the stage series so that dashboards see them before the first request.
        for stage in STAGES:
            self.stage_duration.labels(stage)

    def follow_providers(self, providers: Callable[[], Sequence[str]]) -> None:
        """Export ``grasp_execution_providers_info`` from ``providers()`` (called at each scrape)."""
        self.registry.register(_ProvidersInfo(providers))

    def observe_stages(self, timing_s: dict[str, float]) -> None:
        for stage, seconds in timing_s.items():
            if stage in STAGES:
                self.stage_duration.labels(stage).observe(seconds)

    def render(self) -> bytes:
        return generate_latest(self.registry)


class _ProvidersInfo(Collector):
    def __init__(self, providers: Callable[[], Sequence[str]]) -> None:
        self._providers = providers

    def collect(self) -> Iterator[Metric]:
        fam = InfoMetricFamily("grasp_execution_providers", "Execution providers the model's session runs on")
        fam.add_metric([], {"providers": ",".join(self._providers())})
        yield fam
