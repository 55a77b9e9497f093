"""HTTP API (FastAPI): ``POST /v1/grasp`` (multipart or JSON), health, readiness, metrics, model card.

``create_app(settings, detector)`` builds the app; the server wiring
(:mod:`service.server`) owns the detector's lifecycle. Every error body is
``{"error": {"code", "message"}}`` (FastAPI's own validation errors too).
"""

from __future__ import annotations

import json
import logging
import time
import uuid
from typing import Any

import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.auth import ApiKeyMiddleware
from service.demo import install_demo
from service.detector import Detector
from service.errors import ServiceError, TooLarge
from service.limits import BodyBudget
from service.metrics import CONTENT_TYPE, Metrics
from service.parsing import ErrorBody, GraspRequestJSON, error_response, parse_grasp_request, validation_message
from service.postprocess import detection_json
from service.render import render_router
from service.runtime import runtime_providers
from service.settings import Settings

log = logging.getLogger("service.access")

# --------------------------------------------------------------------------- response schemas (the OpenAPI docs)


class JSONBytes(Response):
    """JSON by orjson: several times faster than ``json.dumps`` on the float lists of a detection, and it
    writes NaN as ``null`` instead of refusing it."""

    media_type = "application/json"

    def render(self, content: Any) -> bytes:
        return orjson.dumps(content, option=orjson.OPT_SERIALIZE_NUMPY)


class PoseOut(BaseModel):
    x: float
    y: float
    z: float
    yaw: float
    width: float = Field(description="opening width in metres")
    frame_id: str


class CategoryOut(BaseModel):
    label: str
    score: float


class GraspOut(BaseModel):
    x: float
    y: float
    theta: float
    width: float
    height: float
    score: float
    corners: list[list[float]]
    pose: PoseOut | None = None
    category: CategoryOut | None = Field(
        default=None, description="the object this grasp grips (models with a per-pixel category map)"
    )


class ModelRef(BaseModel):
    name: str
    version: str


class GraspResponse(BaseModel):
    model: ModelRef
    grasps: list[GraspOut]
    categories: list[CategoryOut]
    timing_ms: dict[str, float]
    depth_used: bool = Field(description="true when the request sent depth; false when the model ran without it")


# --------------------------------------------------------------------------- ASGI middleware


def route_path(scope: Scope) -> str:
    """The path template of the route that served ``scope`` or would have (``/v1/grasp``), else ``unmatched``.

    A request refused before routing (the body budget's 503, the 413 of a declared length, the API key's 401)
    has no ``route`` in its scope: it is matched against the app's routes as the router would (a full match
    first, else one that differs only in method), so that its metrics and access line carry the route it asked
    for. ``unmatched`` is left for paths no route knows.
    """
    path = getattr(scope.get("route"), "path", None)
    if path:
        return str(path)
    partial = None
    for route in getattr(getattr(scope.get("app"), "router", None), "routes", ()):
        match, _ = route.matches(scope)
        if match is Match.FULL:
            return str(route.path)
        if match is Match.PARTIAL and partial is None:
            partial = str(route.path)
    return partial or "unmatched"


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
            method = f"{scope['method']} {route_path(scope)}"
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


# --------------------------------------------------------------------------- the app


def _install_error_handlers(app: FastAPI, metrics: Metrics, retry_after_s: int) -> None:
    """Every error answers with the error body of docs/api.md, counted in the metrics by reason."""
    retry_after = {"Retry-After": str(retry_after_s)}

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
        return error_response(422, "bad_input", validation_message(exc))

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


def _form_schema(default_top_k: int) -> dict[str, Any]:
    """The OpenAPI schema of the multipart form of ``POST /v1/grasp`` (parsed by :mod:`service.parsing`)."""
    return {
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
            "top_k": {"type": "integer", "default": default_top_k},
            "depth_scale": {"type": "number"},
            "camera": {"type": "string", "description": 'JSON {"fx", "fy", "cx", "cy"}'},
            "frame_id": {"type": "string"},
            "roi": {
                "type": "string",
                "description": 'where to look: "full" (the whole frame) or "x,y,width,height" (integers); '
                "absent: the default centred crop",
            },
        },
    }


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

    _install_error_handlers(app, metrics, settings.retry_after_s)

    json_schema = GraspRequestJSON.model_json_schema(ref_template="#/components/schemas/{model}")
    json_defs = json_schema.pop("$defs", {})
    json_schema["properties"]["top_k"]["default"] = settings.default_top_k
    form_schema = _form_schema(settings.default_top_k)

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
        deadline = detector.deadline(arrived=getattr(request.state, "arrived", None))

        async def run_blocking(fn: Any, *args: Any) -> Any:
            return await detector.offload(fn, *args, deadline=deadline)

        req = await parse_grasp_request(request, settings.default_top_k, run_blocking, metrics)
        det = await detector.detect(req.rgb, req.depth, req.options, deadline)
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

    @app.get("/v1/models", summary="The loaded model's card, and the execution providers it runs on")
    async def models() -> dict[str, Any]:
        runtime = detector.runtime
        return {**runtime.card.model_dump(mode="json"), "providers": runtime_providers(runtime)}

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
    app.include_router(render_router(detector, settings))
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
