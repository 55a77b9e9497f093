"""Real servers for the client and load-test tests (their fixtures are in conftest.py, their checks in test_servers.py).

* :func:`grasp_server`: the real ``grasp-serve`` in a subprocess on 127.0.0.1
  (:class:`testsupport.launcher.ServeProcess`), on a tiny ONNX model from :mod:`testsupport.tiny_model`.
* :class:`FakeHttpServer`: a tiny FastAPI app on uvicorn (in a thread) that
  answers ``POST /v1/grasp`` slowly, with a capacity, or with a chosen error.
* :class:`FakeGrpcServer`: a tiny ``grpc`` server of ``grasp.v1.GraspDetector``
  that sleeps, fails with a chosen status, or drops a stream part-way.

Every server binds 127.0.0.1 only and is stopped by the test that started it.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import threading
import time
from collections.abc import AsyncIterator, Iterator
from concurrent import futures
from dataclasses import dataclass, field
from pathlib import Path

import grpc
import uvicorn
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, StreamingResponse

from service.grpc_gen.grasp.v1 import grasp_pb2 as pb
from service.grpc_gen.grasp.v1 import grasp_pb2_grpc as pb_grpc
from testsupport.launcher import HOST, ServeProcess
from testsupport.launcher import free_port as free_port  # re-exported: the client tests import it from here


class ServerHandle(ServeProcess):
    """A :class:`testsupport.launcher.ServeProcess` that counts its finished requests."""

    def http_count(self, method: str = "POST /v1/grasp") -> float:
        """Requests the server has finished for ``method`` (from its Prometheus metrics)."""
        return self.count("http", method)

    def grpc_count(self, method: str) -> float:
        return self.count("grpc", method)


# The names the client tests use, on the one launcher (testsupport/launcher.py).


def start_grasp_server(model: Path, log: Path, http_port: int = 0, grpc_port: int = 0, *extra: str) -> ServerHandle:
    """Launched, not yet ready: :func:`wait_ready` waits."""
    srv = ServerHandle(model, *extra, http_port=http_port, grpc_port=grpc_port, log=log)
    srv.launch()
    return srv


def wait_ready(proc: ServerHandle, log: Path | None = None, timeout_s: float = 90.0) -> tuple[str, str]:
    """Wait for grasp-serve's ready line and ``/readyz``; returns ``(http_url, grpc_url)``."""
    proc.ready_timeout_s = timeout_s
    proc.wait_ready()
    return proc.http, proc.grpc


def stop_process(proc: ServerHandle) -> None:
    proc.stop(timeout=15)


@contextlib.contextmanager
def grasp_server(model: Path, workdir: Path, *extra: str) -> Iterator[ServerHandle]:
    srv = ServerHandle(model, *extra, log=workdir / f"serve-{time.monotonic_ns()}.log")
    srv.start()
    try:
        yield srv
    finally:
        srv.stop(timeout=15)


# --------------------------------------------------------------------------- fake HTTP server


@dataclass
class FakeBehaviour:
    """What the fake HTTP server does with each ``POST /v1/grasp``."""

    delay_s: float = 0.0
    capacity: int = 0  # >0: at most this many requests served at once (the rest wait)
    max_waiting: int = 0  # >0: past this many waiting, reject at once with 503 overloaded
    status: int = 200
    error_code: str = ""
    trickle_s: float = 0.0  # >0: the answer's body comes in chunks this far apart (each read is quick, the whole slow)
    trickle_chunks: int = 6
    seen: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)


DETECTION_BODY = {
    "model": {"name": "fake", "version": "0"},
    "grasps": [
        {"x": 1.0, "y": 2.0, "theta": 0.1, "width": 30.0, "height": 10.0, "score": 0.3, "corners": [[0, 0]] * 4},
        {"x": 5.0, "y": 6.0, "theta": 0.2, "width": 40.0, "height": 12.0, "score": 0.9, "corners": [[1, 1]] * 4},
    ],
    "categories": [{"label": "tool", "score": 0.8}],
    "timing_ms": {"total": 1.0},
}


async def _trickle(b: FakeBehaviour) -> AsyncIterator[bytes]:
    body = json.dumps(DETECTION_BODY).encode()
    step = -(-len(body) // b.trickle_chunks)
    for i in range(0, len(body), step):
        yield body[i : i + step]
        await asyncio.sleep(b.trickle_s)


def fake_app(b: FakeBehaviour) -> FastAPI:
    app = FastAPI()
    waiting = 0
    sem: asyncio.Semaphore | None = None  # made on first use, inside the server's event loop

    @app.post("/v1/grasp", response_model=None)
    async def grasp(request: Request) -> JSONResponse | StreamingResponse:
        nonlocal waiting, sem
        await request.body()
        with b.lock:
            b.seen += 1
        if b.status != 200:
            headers = {"Retry-After": "1"} if b.status == 503 else None
            body = {"error": {"code": b.error_code, "message": "fake says no"}}
            return JSONResponse(body, status_code=b.status, headers=headers)
        if b.capacity:
            sem = sem or asyncio.Semaphore(b.capacity)
            if b.max_waiting and sem.locked() and waiting >= b.max_waiting:
                body = {"error": {"code": "overloaded", "message": "queue full"}}
                return JSONResponse(body, status_code=503, headers={"Retry-After": "1"})
            waiting += 1
            async with sem:
                waiting -= 1
                await asyncio.sleep(b.delay_s)
        elif b.delay_s:
            await asyncio.sleep(b.delay_s)
        if b.trickle_s:
            return StreamingResponse(_trickle(b), media_type="application/json")
        return JSONResponse(DETECTION_BODY)

    return app


class FakeHttpServer:
    """uvicorn serving :func:`fake_app` from a thread, on 127.0.0.1 (``port=0``: a free one)."""

    def __init__(self, behaviour: FakeBehaviour, port: int = 0) -> None:
        self.behaviour = behaviour
        config = uvicorn.Config(fake_app(behaviour), host=HOST, port=port, log_level="warning", lifespan="off")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> FakeHttpServer:
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("fake HTTP server did not start")
            time.sleep(0.01)
        port = self.server.servers[0].sockets[0].getsockname()[1]
        self.url = f"http://{HOST}:{port}"
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)


# --------------------------------------------------------------------------- fake gRPC server


@dataclass
class FakeGrpcBehaviour:
    delay_s: float = 0.0
    abort_code: grpc.StatusCode | None = None
    drop_first_stream_after: int = -1  # >=0: the first stream ends UNAVAILABLE after this many answers
    seen: int = 0
    streams: int = 0
    frames: list[int] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)


def _response(seq: int = 0) -> pb.DetectResponse:
    return pb.DetectResponse(
        model=pb.ModelInfo(name="fake", version="0"),
        grasps=[pb.Grasp(x=1, y=2, theta=0.1, width=30, height=10, score=0.9)],
        sequence=seq,
    )


class _FakeDetector(pb_grpc.GraspDetectorServicer):
    def __init__(self, b: FakeGrpcBehaviour) -> None:
        self.b = b

    def Detect(self, request: pb.DetectRequest, context: grpc.ServicerContext) -> pb.DetectResponse:
        with self.b.lock:
            self.b.seen += 1
        if self.b.abort_code is not None:
            context.abort(self.b.abort_code, "fake says no")
        time.sleep(self.b.delay_s)
        return _response()

    def StreamDetect(
        self, request_iterator: Iterator[pb.DetectRequest], context: grpc.ServicerContext
    ) -> Iterator[pb.DetectResponse]:
        with self.b.lock:
            self.b.streams += 1
            first = self.b.streams == 1
        for answered, req in enumerate(request_iterator):
            with self.b.lock:
                self.b.seen += 1
            if first and answered == self.b.drop_first_stream_after:
                context.abort(grpc.StatusCode.UNAVAILABLE, "fake restart")
            if self.b.abort_code is not None:
                context.abort(self.b.abort_code, "fake says no")
            time.sleep(self.b.delay_s)
            with self.b.lock:
                self.b.frames.append(req.sequence)
            yield _response(req.sequence)


class FakeGrpcServer:
    def __init__(self, behaviour: FakeGrpcBehaviour) -> None:
        self.behaviour = behaviour
        self.server = grpc.server(futures.ThreadPoolExecutor(max_workers=8))
        pb_grpc.add_GraspDetectorServicer_to_server(_FakeDetector(behaviour), self.server)
        port = self.server.add_insecure_port(f"{HOST}:0")
        self.url = f"grpc://{HOST}:{port}"

    def __enter__(self) -> FakeGrpcServer:
        self.server.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.stop(0).wait(5)
