"""The request of ``POST /v1/grasp``, parsed for every endpoint that takes it, and the error body they answer with.

Used by :mod:`service.http_app` (``/v1/grasp``), :mod:`service.render` (``/v1/grasp/render``) and
:mod:`service.demo` (``/demo/depth``), so that none of them imports another.

The CPU-heavy part of a JSON request (validating up to ``max_body_bytes`` of JSON and decoding the
base64 images) runs through ``run_blocking``, the detector's pool (:meth:`service.pipeline.Detector.offload`),
never on the event loop: 32 MB of base64 is tens of milliseconds during which no other connection
would be served.
"""

from __future__ import annotations

import binascii
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.datastructures import UploadFile
from starlette.requests import Request

from service.errors import BadInput, BadRequest, UnsupportedMediaType
from service.pipeline import Camera, Options

FORM_FIELDS = {"rgb", "depth", "top_k", "depth_scale", "camera", "frame_id"}

#: Runs ``fn(*args)`` off the event loop and returns its result (the detector's pool, under the request deadline).
RunBlocking = Callable[..., Awaitable[Any]]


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
    top_k: int | None = Field(
        default=None, description="how many grasps to return (default: the server's GRASP_DEFAULT_TOP_K, 5)"
    )
    depth_scale: float | None = Field(default=None, gt=0, description="metres per stored depth unit")
    camera: CameraModel | None = Field(default=None, description="pinhole intrinsics; adds each grasp's 3-D pose")
    frame_id: str = Field(default="", max_length=256, description="echoed in each pose")


class ErrorDetail(BaseModel):
    code: str
    message: str


class ErrorBody(BaseModel):
    error: ErrorDetail


def error_response(status: int, code: str, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": {"code": code, "message": message}}, status_code=status, headers=headers)


def validation_message(exc: ValidationError | RequestValidationError) -> str:
    parts = []
    for e in exc.errors()[:5]:
        loc = ".".join(str(p) for p in e.get("loc", ()) if p != "body") or "body"
        parts.append(f"{loc}: {e.get('msg', 'invalid')}")
    return "; ".join(parts)


# --------------------------------------------------------------------------- parsing


@dataclass(frozen=True)
class GraspRequest:
    """A parsed request: encoded images (``depth`` ``None`` where none was sent) and the options."""

    rgb: bytes
    depth: bytes | None
    options: Options


def _b64(value: str, what: str) -> bytes:
    try:
        return binascii.a2b_base64(value, strict_mode=True)
    except (binascii.Error, ValueError):
        raise BadRequest(f"{what}: not valid base64") from None


def parse_json_body(body: bytes, default_top_k: int) -> GraspRequest:
    """A JSON body -> :class:`GraspRequest` (CPU-bound: run it off the event loop)."""
    try:
        req = GraspRequestJSON.model_validate_json(body)
    except ValidationError as exc:
        if any(e.get("type") == "json_invalid" for e in exc.errors()):
            raise BadRequest("request body is not valid JSON") from None
        raise BadInput(validation_message(exc)) from None
    cam = Camera(**req.camera.model_dump()) if req.camera else None
    top_k = default_top_k if req.top_k is None else req.top_k
    opts = Options(top_k=top_k, depth_scale=req.depth_scale, camera=cam, frame_id=req.frame_id)
    return GraspRequest(_b64(req.rgb, "rgb"), None if req.depth is None else _b64(req.depth, "depth"), opts)


def form_number(value: Any, name: str, kind: type) -> Any:
    if not isinstance(value, str):
        raise BadInput(f"{name} must be a plain form field")
    try:
        return kind(value)
    except ValueError:
        raise BadInput(f"{name} must be a {kind.__name__}, got {value[:40]!r}") from None


def form_depth_scale(value: Any) -> float | None:
    depth_scale = None if value is None else form_number(value, "depth_scale", float)
    if depth_scale is not None and not depth_scale > 0:
        raise BadInput("depth_scale must be a positive number")
    return depth_scale


async def _parse_form(request: Request, default_top_k: int) -> GraspRequest:
    form = await request.form(max_files=2, max_fields=len(FORM_FIELDS), max_part_size=64 * 1024)
    try:
        unknown = set(form.keys()) - FORM_FIELDS
        if unknown:
            raise BadInput(
                f"unknown form fields: {', '.join(sorted(unknown))} (allowed: {', '.join(sorted(FORM_FIELDS))})"
            )
        files: dict[str, bytes] = {}
        for name in ("rgb", "depth"):
            f = form.get(name)
            if f is None:
                if name == "depth":  # whether the model may go without is the pipeline's call (its card)
                    continue
                raise BadInput(f"{name}: missing file")
            if not isinstance(f, UploadFile):
                raise BadInput(f"{name} must be sent as a file part (with a filename)")
            files[name] = await f.read()
        raw_top_k = form.get("top_k")
        top_k = default_top_k if raw_top_k is None else form_number(raw_top_k, "top_k", int)
        depth_scale = form_depth_scale(form.get("depth_scale"))
        cam = None
        if (raw_cam := form.get("camera")) is not None:
            if not isinstance(raw_cam, str):
                raise BadInput("camera must be a JSON form field {fx, fy, cx, cy}")
            try:
                cm = CameraModel.model_validate_json(raw_cam)
            except ValidationError as exc:
                raise BadInput("camera: " + validation_message(exc)) from None
            cam = Camera(**cm.model_dump())
        frame_id = form.get("frame_id", "")
        if not isinstance(frame_id, str) or len(frame_id) > 256:
            raise BadInput("frame_id must be a string of at most 256 characters")
        return GraspRequest(files["rgb"], files.get("depth"), Options(top_k, depth_scale, cam, frame_id))
    finally:
        await form.close()


async def parse_grasp_request(request: Request, default_top_k: int, run_blocking: RunBlocking) -> GraspRequest:
    """The body of ``POST /v1/grasp`` (and of every endpoint that takes the same request): multipart or JSON.

    Depth is ``None`` where the request left it out; ``top_k`` is ``default_top_k`` where it did.
    """
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype == "multipart/form-data":
        return await _parse_form(request, default_top_k)
    if ctype == "application/json":
        body = await request.body()
        return await run_blocking(parse_json_body, body, default_top_k)  # type: ignore[no-any-return]
    raise UnsupportedMediaType(
        f"content type {ctype or '(none)'!r} is not supported; send multipart/form-data or application/json"
    )
