"""Service settings: one object, environment prefix ``GRASP_``, built at start-up and passed down.

Tests build their own (``Settings(max_batch_size=4, ...)``); nothing reads the
environment after start-up.
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from service.providers import parse_providers

#: The bundled models: ``NAME.onnx`` with ``NAME.json`` beside it; ``--model NAME`` / ``GRASP_MODEL=NAME`` picks one.
BUNDLED_MODELS = Path(__file__).resolve().parent / "models"
#: The bundled default model (``default.json`` beside it).
DEFAULT_MODEL = BUNDLED_MODELS / "default.onnx"


def bundled_model_names() -> list[str]:
    """Names of the bundled models (``default`` first)."""
    names = sorted(p.stem for p in BUNDLED_MODELS.glob("*.onnx") if p.with_suffix(".json").is_file())
    return sorted(names, key=lambda n: n != "default")


def resolve_model_name(value: Path) -> Path:
    """A bare name (no folder, no suffix: ``multi-object``) is a bundled model's; anything else is a path. An
    unknown bare name is a ``ValueError`` listing the bundled ones."""
    text = str(value)
    if "/" in text or value.suffix:
        return value
    path = BUNDLED_MODELS / f"{text}.onnx"
    if path.is_file():
        return path
    if value.exists():  # a local file that happens to have no suffix
        return value
    raise ValueError(f"no bundled model named {text!r}; bundled: {', '.join(bundled_model_names())} (or a path)")


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="GRASP_", extra="ignore", protected_namespaces=())

    host: str = Field(default="127.0.0.1", description="address both servers bind; 127.0.0.1 unless told otherwise")
    http_port: int = Field(default=8000, ge=0, le=65535, description="0 picks a free port")
    grpc_port: int = Field(default=50051, ge=0, le=65535, description="0 picks a free port")
    model: Path = Field(
        default=DEFAULT_MODEL,
        description="MODEL.onnx (its card MODEL.json beside it), or a bundled model's name: default, multi-object",
    )

    max_batch_size: int = Field(default=16, ge=1, description="1 turns batching off")
    max_batch_delay_ms: float = Field(
        default=5.0, ge=0, description="longest wait for a batch to fill, counted from its oldest request"
    )
    max_queue: int = Field(
        default=64,
        ge=1,
        description="requests waiting (for a decode thread or for inference); past it, new ones are refused at once",
    )
    request_timeout_ms: float = Field(default=2000.0, gt=0, description="per-request deadline, from arrival")
    inference_stall_s: float = Field(
        default=10.0,
        gt=0,
        description="a batch still running after this long marks the server not ready (a wedged session), "
        "until it ends",
    )
    retry_after_s: int = Field(default=1, ge=0, description="Retry-After sent with 503")

    inference_lanes: int = Field(
        default=1,
        ge=1,
        description="model runs (batches) in flight at once, each in its own thread with intra_op_threads threads",
    )
    providers: str = Field(
        default="cpu",
        description="onnxruntime execution providers, an ordered comma list of short names (cpu, cuda, tensorrt, "
        "openvino, ...; service/providers.py); one not installed stops start-up unless a later one is",
    )
    intra_op_threads: int = Field(
        default=0, ge=0, description="onnxruntime intra-op threads per run; 0 = the machine's cores / inference_lanes"
    )
    intra_op_spinning: bool = Field(
        default=False, description="let onnxruntime threads spin between ops (steals CPU from decoding when off-peak)"
    )
    preprocess_workers: int = Field(
        default=0, ge=0, description="threads decoding and preprocessing; 0 = the machine's cores"
    )
    split_decode: bool = Field(
        default=True,
        description="while decode threads are idle, decode and encode a frame's depth on a thread of its own, "
        "beside its colour (lower latency at low load; no effect on a busy server)",
    )
    stream_window: int = Field(default=4, ge=1, description="frames of one StreamDetect stream processed at once")

    max_body_bytes: int = Field(default=32 * 1024 * 1024, ge=1024, description="largest HTTP request body")
    max_inflight_body_bytes: int = Field(
        default=64 * 1024 * 1024,
        ge=1024,
        description="HTTP request bodies being received or held at once, in bytes (each counts its Content-Length, "
        "at least 64 KiB); a request that does not fit gets 503 before its body is read",
    )
    max_inflight_grpc_bytes: int = Field(
        default=64 * 1024 * 1024,
        ge=1024,
        description="gRPC request messages held at once (unary calls and stream frames, each counting its size, at "
        "least 64 KiB), in bytes; a call that does not fit is RESOURCE_EXHAUSTED, a stream frame gets that error "
        "in its own response",
    )
    max_image_pixels: int = Field(
        default=4096 * 4096, ge=1, description="largest image (width x height), checked first"
    )
    grpc_max_message_bytes: int = Field(
        default=16 * 1024 * 1024,
        ge=1024,
        description="largest gRPC message (a raw 1280x720 RGB + float32 depth is 6.5 MB)",
    )
    max_top_k: int = Field(default=100, ge=1, description="largest top_k a request may ask for")
    default_top_k: int = Field(default=5, ge=1)

    http_keep_alive_s: float = Field(
        default=75.0,
        gt=0,
        description="idle HTTP keep-alive before the server closes a connection; longer than clients' own "
        "(httpx 5 s, nginx 60 s), so that the client, not the server, closes idle ones: otherwise a request "
        "sent as the server closes is lost in transit",
    )
    shutdown_grace_s: float = Field(default=10.0, ge=0, description="time to finish in-flight work after SIGTERM")
    log_level: str = "info"

    api_key: SecretStr | None = Field(
        default=None,
        description="when set, every HTTP and gRPC call but health checks must carry it "
        "(Authorization: Bearer KEY, or x-api-key: KEY); compared in constant time",
    )
    grpc_tls_cert: Path | None = Field(default=None, description="PEM certificate chain: gRPC serves TLS with it")
    grpc_tls_key: Path | None = Field(default=None, description="PEM private key of grpc_tls_cert")
    grpc_tls_client_ca: Path | None = Field(
        default=None, description="PEM CA bundle: when set, gRPC clients must present a certificate it signed (mTLS)"
    )

    tracemalloc_frames: int = Field(
        default=0,
        ge=0,
        description="0: off. N > 0: trace Python allocations with N frames each (tracemalloc, from start-up), and "
        "at each SIGUSR1 append the largest allocation sites to tracemalloc_file (service/memtrace.py); slows the "
        "server",
    )
    tracemalloc_file: Path | None = Field(
        default=None, description="JSON-lines file the tracemalloc dumps are appended to (needed with frames > 0)"
    )

    @field_validator("model")
    @classmethod
    def _bundled_name(cls, value: Path) -> Path:
        return resolve_model_name(value)

    @field_validator("providers")
    @classmethod
    def _known_providers(cls, value: str) -> str:
        parse_providers(value)  # unknown or repeated names are a settings error at start-up
        return value

    @model_validator(mode="after")
    def _tls_pair(self) -> Settings:
        if (self.grpc_tls_cert is None) != (self.grpc_tls_key is None):
            raise ValueError("grpc_tls_cert and grpc_tls_key must be set together")
        if self.grpc_tls_client_ca is not None and self.grpc_tls_cert is None:
            raise ValueError("grpc_tls_client_ca needs grpc_tls_cert and grpc_tls_key")
        if self.max_inflight_body_bytes < self.max_body_bytes:
            raise ValueError("max_inflight_body_bytes must be at least max_body_bytes, or the largest bodies never fit")
        if self.max_inflight_grpc_bytes < self.grpc_max_message_bytes:
            raise ValueError(
                "max_inflight_grpc_bytes must be at least grpc_max_message_bytes, or the largest messages never fit"
            )
        if self.tracemalloc_frames > 0 and self.tracemalloc_file is None:
            raise ValueError("tracemalloc_frames needs tracemalloc_file (where the dumps go)")
        if self.api_key is not None:
            key = self.api_key.get_secret_value()
            if not key:
                raise ValueError("api_key must not be empty (leave it unset to turn authentication off)")
            # It travels in HTTP headers and gRPC metadata, which are ASCII.
            if not (key.isascii() and key.isprintable() and " " not in key):
                raise ValueError("api_key must be printable ASCII without spaces")
        return self

    def provider_names(self) -> list[str]:
        """``providers`` as onnxruntime provider names, in order (``cuda,cpu`` -> ``CUDAExecutionProvider``, ...)."""
        return parse_providers(self.providers)

    def intra_op(self) -> int:
        """onnxruntime threads per model run: ``intra_op_threads``, or the cores shared by the lanes."""
        if self.intra_op_threads > 0:
            return self.intra_op_threads
        return max(1, self.cpu_threads(0) // self.inference_lanes)

    def cpu_threads(self, value: int) -> int:
        """``0`` -> the cores this process may use."""
        if value > 0:
            return value
        try:
            return max(1, len(os.sched_getaffinity(0)))
        except AttributeError:  # not on Linux
            return max(1, os.cpu_count() or 1)


def apply_opencv_limits(settings: Settings) -> bool:
    """Set OpenCV's own decoder pixel cap (``OPENCV_IO_MAX_IMAGE_PIXELS``) to ``settings.max_image_pixels``.

    A second line of defence behind the header checks of :mod:`service.formats`: OpenCV reads the
    variable once, when the library loads, so this must run before anything imports ``cv2`` (grasp-serve
    calls it first thing). Returns ``False`` when ``cv2`` is already loaded and the cap could not be applied.
    """
    value = str(settings.max_image_pixels)
    already = "cv2" in sys.modules and os.environ.get("OPENCV_IO_MAX_IMAGE_PIXELS") != value
    os.environ["OPENCV_IO_MAX_IMAGE_PIXELS"] = value
    if already:
        logging.getLogger("service.settings").warning(
            "cv2 was imported before the pixel cap was set: OpenCV keeps its default (the header checks still apply)"
        )
    return not already
