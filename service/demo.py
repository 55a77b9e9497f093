"""The demo page and what it needs: ``GET /``, ``POST /v1/grasp/render``, live stats, depth preview, samples.

Installed on the HTTP app by :func:`install_demo` (one call in
:func:`service.http_app.create_app`):

* ``GET /``: a static page (``service/static/index.html``, plain HTML/CSS/JS,
  no build step, nothing from a CDN) that sends an RGB-D pair (or RGB alone,
  when the model's card says ``"depth": "optional"``) to ``POST /v1/grasp``
  and draws the returned grasps on a canvas from their corners, with a live
  panel fed by ``GET /demo/stats``;
* ``POST /v1/grasp/render``: the request of ``POST /v1/grasp`` (same parsing,
  same pipeline), answered with a PNG of the sent RGB image with the grasps
  drawn by :func:`service.draw.draw_grasps`; its size is the input's;
* ``GET /demo/stats``: requests per second, p50/p99 latency, error rate, mean
  batch size and queue depth over the last ``window`` seconds, computed from
  the instance's Prometheus metrics (:class:`LiveStats`);
* ``POST /demo/depth``: multipart ``depth`` (+ ``depth_scale``) -> a colour PNG of
  the depth channel, decoded exactly as the pipeline decodes it (browsers
  cannot show float TIFF or 16-bit PNG);
* ``GET /demo/samples``: the bundled synthetic sample pairs, served from
  ``/demo/static/``.

The samples are 320 x 240 scenes of ``grasp-synth`` (``training/data/synthetic.py``)::

    grasp-synth /tmp/synth --n 10 --seed 3 --width 320 --height 240 --views-per-object 1 --depth-files tiff

images 101 (handle), 103 (box), 108 (bar) and 106 (disc), stored as JPEG
(quality 90) RGB and 16-bit PNG depth in millimetres (the float TIFF times
1000, rounded) to keep them small.
"""

from __future__ import annotations

import dataclasses
import math
import re
import time
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from fastapi import APIRouter, FastAPI, Query, Request
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile

from service.draw import draw_grasps
from service.errors import BadInput, TooLarge, UnsupportedMediaType
from service.metrics import Metrics
from service.pipeline import Detection, Detector, decode_images
from service.preprocess import F32, U8, ImageDecodeError, ImageTooLargeError, decode_depth, depth_to_u8
from service.settings import Settings

STATIC_DIR = Path(__file__).resolve().parent / "static"
STATIC_PREFIX = "/demo/static"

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
_SAMPLE_RGB = re.compile(r"^sample-([a-z0-9_]+)-rgb\.(?:jpg|png)$")


# --------------------------------------------------------------------------- live stats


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


# --------------------------------------------------------------------------- rendering


def render_png(rgb: U8, det: Detection) -> bytes:
    """The sent image with the grasps drawn (top grasp prominent), as PNG bytes of the same size."""
    drawn = draw_grasps(rgb, det.corners, det.scores) if len(det.scores) else rgb
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(drawn[..., ::-1]))
    if not ok:  # pragma: no cover - cv2 encodes any uint8 (H, W, 3)
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def depth_preview_png(depth: F32) -> bytes:
    """Depth (metres, 0 = invalid) -> colour PNG: near warm, far cool (TURBO over robust percentiles), holes black."""
    u8 = depth_to_u8(depth)
    colour = cv2.applyColorMap(u8, cv2.COLORMAP_TURBO)
    colour[u8 == 0] = 0
    ok, buf = cv2.imencode(".png", colour)
    if not ok:  # pragma: no cover
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def _decode_depth_only(data: bytes, depth_scale: float | None, max_pixels: int) -> F32:
    try:
        return decode_depth(data, depth_scale, max_pixels)
    except ImageTooLargeError as exc:
        raise TooLarge(str(exc)) from None
    except ImageDecodeError as exc:
        raise BadInput(str(exc)) from None


def _server_timing(timing_ms: dict[str, float]) -> str:
    return ", ".join(f"{k};dur={v:.3f}" for k, v in timing_ms.items())


# --------------------------------------------------------------------------- routes


def list_samples(static_dir: Path = STATIC_DIR) -> list[dict[str, str]]:
    """Bundled sample pairs: ``sample-NAME-rgb.{jpg,png}`` with ``sample-NAME-depth.{png,tiff,npy}`` beside it."""
    out = []
    for rgb in sorted(static_dir.glob("sample-*-rgb.*")):
        m = _SAMPLE_RGB.match(rgb.name)
        if not m:
            continue
        name = m.group(1)
        candidates = (static_dir / f"sample-{name}-depth.{ext}" for ext in ("png", "tiff", "npy"))
        depth = next((p for p in candidates if p.is_file()), None)
        if depth is not None:
            out.append({"name": name, "rgb": f"{STATIC_PREFIX}/{rgb.name}", "depth": f"{STATIC_PREFIX}/{depth.name}"})
    return out


_IMAGE_PNG: dict[int | str, dict[str, Any]] = {
    200: {"content": {"image/png": {}}, "description": "PNG of the sent RGB image with the grasps drawn"}
}


def demo_router(detector: Detector, settings: Settings) -> APIRouter:
    from service import http_app  # at call time: http_app installs this module's routes

    router = APIRouter()
    stats = LiveStats(detector.metrics)
    index = STATIC_DIR / "index.html"

    @router.get("/", include_in_schema=False)
    async def page() -> FileResponse:
        return FileResponse(index, media_type="text/html; charset=utf-8", headers={"Cache-Control": "no-cache"})

    @router.post(
        "/v1/grasp/render",
        summary="Detect grasps and answer with a PNG of them drawn on the image",
        description=(
            "The same request as `POST /v1/grasp` (multipart or JSON, same options); the answer is the sent RGB "
            "image, same size, with the grasps drawn: the top one thick with a centre dot, the others fainter. "
            "Opening edges (p0-p1, p2-p3) red, plate edges (p1-p2, p3-p0) cyan. Headers: `X-Grasp-Count`, "
            "`X-Depth-Used` (`false` when no depth was sent to a depth-optional model), "
            "`Server-Timing` (the stages of `timing_ms`)."
        ),
        response_class=Response,
        responses={**_IMAGE_PNG, **{c: {"model": http_app.ErrorBody} for c in (400, 413, 415, 422, 503, 504)}},
        openapi_extra={
            "requestBody": {
                "required": True,
                "description": "as for POST /v1/grasp",
                "content": {
                    "multipart/form-data": {"schema": {"type": "object", "required": ["rgb"]}},
                    "application/json": {"schema": {"type": "object", "required": ["rgb"]}},
                },
            }
        },
    )
    async def render(request: Request) -> Response:
        deadline = detector.deadline()
        rgb_bytes, depth_bytes, opts = await http_app.parse_grasp_request(request)
        t0 = time.perf_counter()
        rgb, depth = await run_in_threadpool(
            decode_images, rgb_bytes, depth_bytes, opts.depth_scale, settings.max_image_pixels
        )
        decode_ms = (time.perf_counter() - t0) * 1000.0
        # Decoded once here (the drawing needs the pixels); the detector takes the arrays as they are.
        # No depth sent stays None, so that the detector applies the card's depth rule as for /v1/grasp.
        sent_depth = None if depth_bytes is None else depth
        det = await detector.detect(rgb, sent_depth, dataclasses.replace(opts, depth_scale=None), deadline)
        body = await run_in_threadpool(render_png, rgb, det)
        timing = dict(det.timing_ms)
        timing["decode"] = round(timing.get("decode", 0.0) + decode_ms, 3)
        timing["total"] = round(timing.get("total", 0.0) + decode_ms, 3)
        headers = {
            "X-Grasp-Count": str(len(det.scores)),
            "X-Depth-Used": "true" if det.depth_used else "false",
            "Server-Timing": _server_timing(timing),
        }
        return Response(body, media_type="image/png", headers=headers)

    @router.get("/demo/stats", summary="Live stats for the demo page: rates over the last `window` seconds")
    async def live_stats(window: float = Query(1.0, gt=0, le=60)) -> JSONResponse:
        body = stats.report(window)
        body["model"] = {"name": detector.card.name, "version": detector.card.version}
        body["ready"] = detector.ready
        return JSONResponse(body, headers={"Cache-Control": "no-store"})

    @router.get("/demo/samples", summary="Bundled synthetic RGB-D sample pairs for the demo page")
    async def samples() -> list[dict[str, str]]:
        return list_samples()

    @router.post("/demo/depth", summary="A colour PNG of a depth image, decoded as the pipeline decodes it")
    async def depth_preview(request: Request) -> Response:
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype != "multipart/form-data":
            raise UnsupportedMediaType("send multipart/form-data with a file field 'depth'")
        form = await request.form(max_files=1, max_fields=2, max_part_size=64 * 1024)
        try:
            f = form.get("depth")
            if not isinstance(f, UploadFile):
                raise BadInput("depth: missing file")
            data = await f.read()
            ds = form.get("depth_scale")
            depth_scale = None if ds is None else http_app.form_number(ds, "depth_scale", float)
            if depth_scale is not None and not depth_scale > 0:
                raise BadInput("depth_scale must be a positive number")
        finally:
            await form.close()
        depth = await run_in_threadpool(_decode_depth_only, data, depth_scale, settings.max_image_pixels)
        body = await run_in_threadpool(depth_preview_png, depth)
        return Response(body, media_type="image/png", headers={"Cache-Control": "no-store"})

    return router


def install_demo(app: FastAPI) -> None:
    """Add the demo routes and static files to an app made by :func:`service.http_app.create_app` (once)."""
    if getattr(app.state, "demo_installed", False):
        return
    detector: Detector = app.state.detector
    settings: Settings = app.state.settings
    app.state.demo_installed = True
    app.include_router(demo_router(detector, settings))
    app.mount(STATIC_PREFIX, StaticFiles(directory=STATIC_DIR), name="demo-static")
