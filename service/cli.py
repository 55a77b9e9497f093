"""``grasp-serve``: HTTP and gRPC in one process (docs/architecture.md, "Contracts").

    grasp-serve [--model PATH] [--http-port 8000] [--grpc-port 50051] [--host 127.0.0.1]

Flags override ``GRASP_*`` environment settings. SIGTERM (or Ctrl-C) stops
taking new work, finishes what is in flight within ``shutdown_grace_s`` and
exits 0. SIGHUP reloads the model file (as ``POST /v1/models/reload``; a
broken file is logged and the old model keeps serving). With ``GRASP_TRACEMALLOC_FRAMES``
set, SIGUSR1 writes the largest Python allocation sites (:mod:`service.memtrace`). A missing, corrupt or
mismatched model fails start-up with one line naming it (exit status 2), not a
traceback.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from pydantic import ValidationError

# Nothing here may import cv2 (service.runtime and service.server do): OpenCV's pixel cap is read from the
# environment when it loads, so cli() sets it from the settings first and imports the server after.
from service.settings import DEFAULT_MODEL, Settings, apply_opencv_limits, bundled_model_names

if TYPE_CHECKING:
    from service.memtrace import MemTrace
    from service.runtime import OnnxRuntime

log = logging.getLogger("service.cli")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="grasp-serve", description="Serve grasp detection over HTTP and gRPC.")
    ap.add_argument(
        "--model",
        type=Path,
        help="MODEL.onnx with MODEL.json beside it, or a bundled model's name: "
        f"{', '.join(bundled_model_names())} (default: default)",
    )
    ap.add_argument("--host", help="address to bind (default 127.0.0.1)")
    ap.add_argument("--http-port", type=int, help="HTTP port (default 8000; 0 picks a free one)")
    ap.add_argument("--grpc-port", type=int, help="gRPC port (default 50051; 0 picks a free one)")
    ap.add_argument("--max-batch-size", type=int, help="largest inference batch (1 turns batching off)")
    ap.add_argument("--max-batch-delay-ms", type=float, help="longest wait for a batch, from its oldest request")
    ap.add_argument("--max-queue", type=int, help="requests waiting for inference before 503")
    ap.add_argument("--log-level", help="debug, info, warning, error")
    return ap.parse_args(argv)


def configure_logging(level: str) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    # Access lines are JSON objects already: one per line, nothing around them.
    access = logging.getLogger("service.access")
    access_handler = logging.StreamHandler(sys.stderr)
    access_handler.setFormatter(logging.Formatter("%(message)s"))
    access.handlers[:] = [access_handler]
    access.propagate = False


async def serve(settings: Settings, runtime: OnnxRuntime, memtrace: MemTrace | None = None) -> None:
    from service.server import GraspServer

    server = GraspServer(settings, runtime)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    reloads: set[asyncio.Task[object]] = set()

    def on_hup() -> None:
        task = loop.create_task(server.detector.reload())
        reloads.add(task)
        task.add_done_callback(_reload_done)
        task.add_done_callback(reloads.discard)

    loop.add_signal_handler(signal.SIGHUP, on_hup)
    if memtrace is not None:
        loop.add_signal_handler(signal.SIGUSR1, memtrace.dump_in_thread)
    await server.start()
    # One line on stdout that scripts (and tests) can wait for.
    host = settings.host
    print(f"grasp-serve ready to accept: http={host}:{server.http_port} grpc={host}:{server.grpc_port}")
    sys.stdout.flush()
    await stop.wait()
    log.info("signal received: draining (grace %.1f s)", settings.shutdown_grace_s)
    await server.stop()


def _reload_done(task: asyncio.Task[object]) -> None:
    # A failed reload is already logged by the detector; retrieving the exception keeps asyncio quiet.
    if not task.cancelled():
        task.exception()


def _fail(message: str) -> None:
    print(f"grasp-serve: error: {message}", file=sys.stderr)
    sys.exit(2)


def cli(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    overrides = {
        k: v
        for k, v in {
            "model": args.model,
            "host": args.host,
            "http_port": args.http_port,
            "grpc_port": args.grpc_port,
            "max_batch_size": args.max_batch_size,
            "max_batch_delay_ms": args.max_batch_delay_ms,
            "max_queue": args.max_queue,
            "log_level": args.log_level,
        }.items()
        if v is not None
    }
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        _fail("invalid settings: " + "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors()))
        return
    configure_logging(settings.log_level)
    apply_opencv_limits(settings)
    from service.runtime import ModelLoadError, OnnxRuntime, ProvidersUnavailable
    from service.server import StartupError

    memtrace = None
    if settings.tracemalloc_frames > 0:
        # After the imports (their modules are a fixed size, and tracing them would make every dump several
        # times slower), before the model is loaded.
        from service.memtrace import start

        memtrace = start(settings)

    try:
        runtime = OnnxRuntime(settings.model, settings)
    except ModelLoadError as exc:
        missing_default = settings.model == DEFAULT_MODEL and not isinstance(exc, ProvidersUnavailable)
        hint = " (no bundled default model yet: pass --model PATH)" if missing_default else ""
        _fail(f"{exc}{hint}")
        return
    try:
        asyncio.run(serve(settings, runtime, memtrace))
    except StartupError as exc:
        _fail(str(exc))
    sys.exit(0)


if __name__ == "__main__":
    cli()
