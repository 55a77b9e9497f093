"""HTTP API (FastAPI): ``POST /v1/grasp`` (multipart or JSON), health, readiness, metrics, model card.

``create_app(settings, detector)`` builds the app; the server wiring
(:mod:`service.server`) owns the detector's lifecycle. Every error body is
``{"error": {"code", "message"}}`` (FastAPI's own validation errors too).
"""

from __future__ import annotations

import binascii
import json
import logging
import time
import uuid
from typing import Any

import orjson
import pybase64
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.auth import ApiKeyMiddleware
from service.demo import install_demo
from service.errors import BadInput, BadRequest, ServiceError, TooLarge, UnsupportedMediaType
from service.limits import BodyBudget
from service.metrics import CONTENT_TYPE, Metrics
from service.multipart import parse_form
from service.pipeline import Camera, Detector, Options, detection_json
from service.settings import Settings

log = logging.getLogger("service.access")

FORM_FIELDS = {"rgb", "depth", "top_k", "depth_scale", "camera", "frame_id"}


# --------------------------------------------------------------------------- schemas (also the OpenAPI docs)


class CameraModel(BaseModel):
    model_config = ConfigDict(extra="forbid")
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float


class GraspRequestJSON(BaseModel):
    """JSON form of ``POST /v1/grasp``: images base64-encoded."""

    model_config = ConfigDict(extra="forbid")
    rgb: str = Field(description="base64 PNG/JPEG, 8-bit RGB")
    depth: str | None = Field(
        default=None,
        description="base64 16-bit PNG (mm), float32 TIFF (m) or .npy. May be left out when the model's card "
        'says "depth": "optional" (GET /v1/models): the model then runs on an empty depth channel, the answer '
        'has "depth_used": false and every pose is null; with a "required" model, leaving it out is a 422',
    )
    top_k: int = Field(default=5, description="how many grasps to return")
    depth_scale: float | None = Field(default=None, gt=0, description="metres per stored depth unit")
    camera: CameraModel | None = Field(default=None, description="pinhole intrinsics; adds each grasp's 3-D pose")
    frame_id: str = Field(default="", max_length=256, description="echoed in each pose")


class PoseOut(BaseModel):
    x: float
    y: float
    z: float
    yaw: float
    width: float = Field(description="opening width in metres")
    frame_id: str


class GraspOut(BaseModel):
    x: float
    y: float
    theta: float
    width: float
    height: float
    score: float
    corners: list[list[float]]
    pose: PoseOut | None = None


class CategoryOut(BaseModel):
    label: str
    score: float


class ModelRef(BaseModel):
    name: str
    version: str


class GraspResponse(BaseModel):
    model: ModelRef
    grasps: list[GraspOut]
    categories: list[CategoryOut]
    timing_ms: dict[str, float]
    depth_used: bool = Field(description="true when the request sent depth; false when the model ran without it")


class ErrorDetail(BaseModel):
    code: str
    message: str


class ErrorBody(BaseModel):
    error: ErrorDetail


class JSONBytes(Response):
    """JSON by orjson: several times faster than ``json.dumps`` on the float lists of a detection, and it
    writes NaN as ``null`` instead of refusing it."""

    media_type = "application/json"

    def render(self, content: Any) -> bytes:
        return orjson.dumps(content, option=orjson.OPT_SERIALIZE_NUMPY)


def error_response(status: int, code: str, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": {"code": code, "message": message}}, status_code=status, headers=headers)


# --------------------------------------------------------------------------- ASGI middleware


class AccessMiddleware:
    """Request id, body-size limit, request-duration metric and one structured log line per request.

    Pure ASGI (not ``BaseHTTPMiddleware``) so that streaming bodies are counted
    as they arrive and a body over ``max_body_bytes`` is refused with 413
    before it is all read.
    """

    def __init__(self, app: ASGIApp, metrics: Metrics, max_body_bytes: int) -> None:
        self.app = app
        self.metrics = metrics
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        headers = dict(scope["headers"])
        rid = headers.get(b"x-request-id", b"").decode("latin-1")
        if not rid or len(rid) > 128 or not rid.isprintable():
            rid = uuid.uuid4().hex
        state = scope.setdefault("state", {})
        state["request_id"] = rid
        state["arrived"] = time.monotonic()  # the request deadline counts from here (see Detector.deadline)
        status = 500
        limit = self.max_body_bytes

        async def send_wrapper(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message.setdefault("headers", [])
                message["headers"] = [*message["headers"], (b"x-request-id", rid.encode("latin-1"))]
            await send(message)

        received = 0

        async def receive_wrapper() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise TooLarge(f"request body is over the limit of {limit} bytes")
            return message

        try:
            declared = headers.get(b"content-length")
            if declared is not None and declared.isdigit() and int(declared) > limit:
                self.metrics.rejected.labels(TooLarge.reason).inc()
                resp = error_response(413, TooLarge.code, f"request body is over the limit of {limit} bytes")
                await resp(scope, receive, send_wrapper)
            else:
                await self.app(scope, receive_wrapper, send_wrapper)
        finally:
            route = scope.get("route")
            path = getattr(route, "path", None) or "unmatched"
            method = f"{scope['method']} {path}"
            dt = time.perf_counter() - t0
            self.metrics.request_duration.labels("http", method, str(status)).observe(dt)
            log.info(
                json.dumps(
                    {
                        "event": "request",
                        "request_id": rid,
                        "protocol": "http",
                        "method": method,
                        "status": status,
                        "duration_ms": round(dt * 1000, 3),
                        "client": (scope.get("client") or ("", 0))[0],
                    }
                )
            )


# --------------------------------------------------------------------------- request parsing


def _b64(value: str, what: str) -> bytes:
    # pybase64 (SIMD): 30x faster than binascii on a 2 MB image, with the same strictness; it runs on the event loop.
    try:
        return pybase64.b64decode(value, validate=True)
    except (binascii.Error, ValueError):
        raise BadRequest(f"{what}: not valid base64") from None


def _validation_message(exc: ValidationError | RequestValidationError) -> str:
    parts = []
    for e in exc.errors()[:5]:
        loc = ".".join(str(p) for p in e.get("loc", ()) if p != "body") or "body"
        parts.append(f"{loc}: {e.get('msg', 'invalid')}")
    return "; ".join(parts)


def _parse_json(body: bytes) -> tuple[bytes, bytes | None, Options]:
    try:
        req = GraspRequestJSON.model_validate_json(body)
    except ValidationError as exc:
        if any(e.get("type") == "json_invalid" for e in exc.errors()):
            raise BadRequest("request body is not valid JSON") from None
        raise BadInput(_validation_message(exc)) from None
    cam = Camera(**req.camera.model_dump()) if req.camera else None
    opts = Options(top_k=req.top_k, depth_scale=req.depth_scale, camera=cam, frame_id=req.frame_id)
    return _b64(req.rgb, "rgb"), None if req.depth is None else _b64(req.depth, "depth"), opts


def form_number(value: Any, name: str, kind: type) -> Any:
    if not isinstance(value, str):
        raise BadInput(f"{name} must be a plain form field")
    try:
        return kind(value)
    except ValueError:
        raise BadInput(f"{name} must be a {kind.__name__}, got {value[:40]!r}") from None


def _parse_form(body: bytes, content_type: str) -> tuple[bytes, bytes | None, Options]:
    form = parse_form(body, content_type, max_files=2, max_fields=len(FORM_FIELDS), max_part_size=64 * 1024)
    unknown = set(form) - FORM_FIELDS
    if unknown:
        raise BadInput(f"unknown form fields: {', '.join(sorted(unknown))} (allowed: {', '.join(sorted(FORM_FIELDS))})")
    files: dict[str, bytes] = {}
    for name in ("rgb", "depth"):
        f = form.get(name)
        if f is None:
            if name == "depth":  # whether the model may go without is the pipeline's call (its card)
                continue
            raise BadInput(f"{name}: missing file")
        if f.filename is None:
            raise BadInput(f"{name} must be sent as a file part (with a filename)")
        files[name] = f.data

    def field(name: str) -> str | None:
        part = form.get(name)
        if part is not None and part.filename is not None:
            raise BadInput(f"{name} must be a plain form field")
        return None if part is None else part.value

    tk = field("top_k")
    top_k = form_number("5" if tk is None else tk, "top_k", int)
    ds = field("depth_scale")
    depth_scale = None if ds is None else form_number(ds, "depth_scale", float)
    if depth_scale is not None and not depth_scale > 0:
        raise BadInput("depth_scale must be a positive number")
    cam = None
    if (raw_cam := form.get("camera")) is not None:
        if raw_cam.filename is not None:
            raise BadInput("camera must be a JSON form field {fx, fy, cx, cy}")
        try:
            cm = CameraModel.model_validate_json(raw_cam.value)
        except ValidationError as exc:
            raise BadInput("camera: " + _validation_message(exc)) from None
        cam = Camera(**cm.model_dump())
    frame_part = form.get("frame_id")
    if frame_part is not None and (frame_part.filename is not None or len(frame_part.value) > 256):
        raise BadInput("frame_id must be a string of at most 256 characters")
    frame_id = "" if frame_part is None else frame_part.value
    return files["rgb"], files.get("depth"), Options(top_k, depth_scale, cam, frame_id)


async def parse_grasp_request(request: Request, metrics: Metrics | None = None) -> tuple[bytes, bytes | None, Options]:
    """The body of ``POST /v1/grasp`` (and of every endpoint that takes the same request): multipart or JSON.

    Depth is ``None`` where the request left it out. The body is read whole first (it is bounded by
    ``max_body_bytes``) and parsed in memory: see :mod:`service.multipart`. ``metrics`` gets the
    ``receive`` and ``parse`` stages.
    """
    content_type = request.headers.get("content-type", "")
    ctype = content_type.split(";")[0].strip().lower()
    if ctype not in ("multipart/form-data", "application/json"):
        raise UnsupportedMediaType(
            f"content type {ctype or '(none)'!r} is not supported; send multipart/form-data or application/json"
        )
    t0 = time.perf_counter()
    body = await request.body()
    t1 = time.perf_counter()
    parsed = _parse_form(body, content_type) if ctype == "multipart/form-data" else _parse_json(body)
    if metrics is not None:
        metrics.observe_stages({"receive": t1 - t0, "parse": time.perf_counter() - t1})
    return parsed


# --------------------------------------------------------------------------- the app


def create_app(settings: Settings, detector: Detector) -> FastAPI:
    """The HTTP app over a started-elsewhere :class:`Detector` (see :mod:`service.server`)."""
    metrics = detector.metrics
    card = detector.card
    app = FastAPI(
        title="grasp-detect",
        version=card.version,
        description="Real-time grasp detection (Redmon & Angelova, ICRA 2015) for parallel-plate grippers.",
    )
    app.state.settings = settings
    app.state.detector = detector

    retry_after = {"Retry-After": str(settings.retry_after_s)}

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError) -> JSONResponse:
        if exc.reason:
            metrics.rejected.labels(exc.reason).inc()
        headers = retry_after if exc.http_status == 503 else None
        if exc.http_status >= 500 and exc.http_status not in (503, 504):
            log.error("request %s failed: %s", request.scope.get("state", {}).get("request_id"), exc.message)
        return error_response(exc.http_status, exc.code, exc.message, headers)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        metrics.rejected.labels("bad_input").inc()
        return error_response(422, "bad_input", _validation_message(exc))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed", 400: "bad_request"}.get(exc.status_code, "http_error")
        return error_response(exc.status_code, code, str(exc.detail), getattr(exc, "headers", None))

    @app.exception_handler(ClientDisconnect)
    async def _disconnected(request: Request, exc: ClientDisconnect) -> JSONResponse:
        # The client went away mid-body: not a server fault (no 500, no traceback). Nobody reads this
        # answer; 499 (nginx's "client closed request") marks it in the metrics and the access log.
        metrics.rejected.labels("client_disconnected").inc()
        return error_response(499, "client_disconnected", "the client closed the connection before the body ended")

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error")
        return error_response(500, "internal", "internal server error")

    json_schema = GraspRequestJSON.model_json_schema(ref_template="#/components/schemas/{model}")
    json_defs = json_schema.pop("$defs", {})
    form_schema = {
        "type": "object",
        "required": ["rgb"],
        "properties": {
            "rgb": {"type": "string", "format": "binary", "description": "PNG/JPEG, 8-bit RGB"},
            "depth": {
                "type": "string",
                "format": "binary",
                "description": "16-bit PNG (mm), float32 TIFF (m), .npy. May be left out when the model's card says "
                '"depth": "optional" (then "depth_used" is false and poses are null); else a 422',
            },
            "top_k": {"type": "integer", "default": 5},
            "depth_scale": {"type": "number"},
            "camera": {"type": "string", "description": 'JSON {"fx", "fy", "cx", "cy"}'},
            "frame_id": {"type": "string"},
        },
    }

    @app.post(
        "/v1/grasp",
        summary="Detect grasps in one RGB-D image (RGB alone for a depth-optional model)",
        response_model=GraspResponse,
        responses={c: {"model": ErrorBody} for c in (400, 413, 415, 422, 503, 504)},
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {
                    "multipart/form-data": {"schema": form_schema},
                    "application/json": {"schema": json_schema},
                },
            }
        },
    )
    async def grasp(request: Request) -> Response:
        # Refuse before reading and parsing the body: under overload, parsing bodies only to refuse them
        # would keep the event loop busy and delay every other connection.
        detector.admit()
        rgb, depth, opts = await parse_grasp_request(request, metrics)
        det = await detector.detect(
            rgb, depth, opts, detector.deadline(arrived=getattr(request.state, "arrived", None))
        )
        t0 = time.perf_counter()
        resp = JSONBytes(detection_json(det, det.model or detector.card))
        metrics.observe_stages({"encode": time.perf_counter() - t0})
        return resp

    @app.get("/healthz", summary="Liveness")
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/readyz", summary="Readiness: model loaded and warmed up, not shutting down")
    async def readyz() -> JSONResponse:
        ok = detector.ready
        return JSONResponse({"ready": ok}, status_code=200 if ok else 503)

    @app.get("/metrics", summary="Prometheus metrics")
    async def metrics_endpoint() -> Response:
        return Response(metrics.render(), media_type=CONTENT_TYPE)

    @app.get("/v1/models", summary="The loaded model's card")
    async def models() -> dict[str, Any]:
        return detector.card.model_dump(mode="json")

    @app.post(
        "/v1/models/reload",
        summary="Load the configured model file again and swap it in atomically",
        description="Takes no body: the file is the one the server was started with (no request names a path). "
        "If the new model cannot be loaded or warmed up, the previous one keeps serving and the answer is 409.",
        responses={409: {"model": ErrorBody}},
    )
    async def reload_model() -> dict[str, Any]:
        new = await detector.reload()
        return {"model": {"name": new.name, "version": new.version}, "reloads": detector.reloads}

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            schema.setdefault("components", {}).setdefault("schemas", {}).update(json_defs)
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    install_demo(app)
    if settings.api_key is not None:
        # Added first, so it runs inside AccessMiddleware: refused calls are still logged and counted.
        app.add_middleware(ApiKeyMiddleware, api_key=settings.api_key.get_secret_value(), metrics=metrics)
    # Added before AccessMiddleware, so it runs inside it: its refusals are logged and counted too.
    app.add_middleware(
        BodyBudget,
        budget_bytes=settings.max_inflight_body_bytes,
        timeout_s=settings.request_timeout_ms / 1000.0,
        retry_after_s=settings.retry_after_s,
        metrics=metrics,
    )
    app.add_middleware(AccessMiddleware, metrics=metrics, max_body_bytes=settings.max_body_bytes)
    return app
