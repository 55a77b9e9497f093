"""Senders: one per transport (HTTP, gRPC unary, gRPC streams), each sending pre-built payloads and
answering with a status string (``"200"``, ``"OK"``, ``"timeout"``, ...)."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import deque
from dataclasses import asdict, dataclass
from typing import Any

import grpc
import grpc.aio
import httpx

from grasp_client.frames import Frame
from grasp_client.grpc_gen.grasp.v1 import grasp_pb2 as pb
from grasp_client.grpc_transport import CHANNEL_OPTIONS, grpc_address
from grasp_client.grpc_transport import build_request as grpc_request
from grasp_client.http_transport import GRASP_PATH, DetectOptions, encode_body
from grasp_client.http_transport import build_request as http_request
from grasp_client.loadtest.config import DETECT_METHOD, STREAM_METHOD, LoadConfig, RecordFn
from grasp_client.loadtest.payloads import with_sequence
from grasp_client.types import as_roi


def _http_status_of(exc: httpx.HTTPError) -> str:
    if isinstance(exc, httpx.TimeoutException):
        return "timeout"
    if isinstance(exc, httpx.ConnectError):
        return "connect_error"
    return "transport_error"


class HttpSender:
    """Pre-encoded ``POST /v1/grasp`` bodies over one pooled ``httpx.AsyncClient``."""

    def __init__(self, cfg: LoadConfig, frames: list[Frame]) -> None:
        opts = DetectOptions(top_k=cfg.top_k, roi=as_roi(cfg.roi))
        self.bodies = [encode_body(http_request(f, opts, cfg.http_body)) for f in frames]
        max_conn = cfg.concurrency if cfg.mode == "closed" else max(cfg.concurrency, cfg.max_inflight)
        limits = httpx.Limits(max_connections=max_conn, max_keepalive_connections=max_conn)
        self.client = httpx.AsyncClient(base_url=cfg.target, limits=limits, timeout=httpx.Timeout(cfg.timeout_s))
        self.timeout_s = cfg.timeout_s

    async def request(self, worker: int, i: int) -> str:
        body, ctype = self.bodies[i % len(self.bodies)]
        try:
            # httpx's timeout bounds each phase (pool, connect, write, read) on its own, so one request could
            # take several times --timeout; the deadline is the whole request's, like the gRPC senders'.
            async with asyncio.timeout(self.timeout_s):
                resp = await self.client.post(GRASP_PATH, content=body, headers={"content-type": ctype})
        except TimeoutError:
            return "timeout"
        except httpx.HTTPError as exc:
            return _http_status_of(exc)
        return str(resp.status_code)

    async def close(self) -> None:
        await self.client.aclose()


def _channel(cfg: LoadConfig) -> grpc.aio.Channel:
    # A local subchannel pool gives each channel its own TCP connection (grpc shares them by default).
    options = [*CHANNEL_OPTIONS, ("grpc.use_local_subchannel_pool", 1)]
    return grpc.aio.insecure_channel(grpc_address(cfg.target), options=options)


def _grpc_payloads(cfg: LoadConfig, frames: list[Frame], deadline_ms: int = 0) -> list[bytes]:
    opts = DetectOptions(top_k=cfg.top_k, roi=as_roi(cfg.roi))
    return [grpc_request(f, opts, cfg.encoding, deadline_ms=deadline_ms).SerializeToString() for f in frames]


def _rpc_status(exc: grpc.RpcError) -> str:
    code = exc.code() if hasattr(exc, "code") else None
    return code.name if code is not None else "UNKNOWN"


async def _call_status(call: Any, exc: grpc.RpcError) -> str:
    """The stream's own status where a write or read failed because the call had ended: grpc.aio reports
    INTERNAL "Internal error from Core" then, in place of what ended the call."""
    status = _rpc_status(exc)
    if status == "INTERNAL" and call.done():
        with contextlib.suppress(Exception):
            return (await call.code()).name  # type: ignore[no-any-return]
    return status


class GrpcUnarySender:
    """Pre-serialized ``Detect`` calls spread over a few channels."""

    def __init__(self, cfg: LoadConfig, frames: list[Frame]) -> None:
        self.payloads = _grpc_payloads(cfg, frames)
        self.timeout_s = cfg.timeout_s
        # A handful of connections is enough for HTTP/2 multiplexing; one per worker would cost the
        # 2-core box more in client threads than it shows about the server.
        self.channels = [_channel(cfg) for _ in range(max(1, min(cfg.concurrency, 4)))]
        # No serializer: the payloads are already bytes. The answer is parsed (a malformed one is an error).
        self.calls = [
            ch.unary_unary(DETECT_METHOD, request_serializer=None, response_deserializer=pb.DetectResponse.FromString)
            for ch in self.channels
        ]

    async def request(self, worker: int, i: int) -> str:
        call = self.calls[(worker if worker >= 0 else i) % len(self.calls)]
        try:
            await call(self.payloads[i % len(self.payloads)], timeout=self.timeout_s)
        except grpc.RpcError as exc:
            return _rpc_status(exc)
        return "OK"

    async def close(self) -> None:
        for ch in self.channels:
            await ch.close()


class _Stream:
    """One ``StreamDetect`` call with its unanswered frames: ``(sequence, scheduled time, written at)``."""

    def __init__(self, method: Any) -> None:
        self.call = method()
        self.pending: deque[tuple[int, float, float]] = deque()


@dataclass
class StreamFrames:
    """What the streams' frames got (``stream_frames`` in the result): ``sent`` frames written; ``answered_once``
    got exactly one answer (grasps or their own error); ``unanswered`` none (the stream failed, or an answer
    skipped them); ``unexpected`` answers matched no frame waiting (a duplicate, or never sent); ``late`` answers
    that came more than the frame's deadline after it was written (``--deadline-ms``; null without one), and
    ``max_late_ms`` the most any was past it."""

    sent: int = 0
    answered_once: int = 0
    unanswered: int = 0
    unexpected: int = 0
    late: int | None = None
    max_late_ms: float | None = None

    def answered(self, written: float, now: float, deadline_s: float | None) -> None:
        self.answered_once += 1
        if deadline_s is not None:
            over = now - written - deadline_s
            self.late = (self.late or 0) + (over > 0)
            if over > 0:
                self.max_late_ms = max(self.max_late_ms or 0.0, over * 1000.0)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _frame_status(resp: pb.DetectResponse) -> str | None:
    """A frame's own error code (the stream went on), or None when it was answered with grasps."""
    return (resp.error.code or "UNKNOWN") if resp.HasField("error") else None


class GrpcStreamSender:
    """``--concurrency`` concurrent ``StreamDetect`` streams; a stream that fails is reopened."""

    def __init__(self, cfg: LoadConfig, frames: list[Frame]) -> None:
        self.cfg = cfg
        self.payloads = _grpc_payloads(cfg, frames, cfg.deadline_ms)
        self.deadline_s = cfg.deadline_ms / 1000.0 if cfg.deadline_ms > 0 else None
        self.frames = StreamFrames()
        if self.deadline_s is not None:
            self.frames.late = 0
        self.channels = [_channel(cfg) for _ in range(max(1, min(cfg.concurrency, 4)))]
        self.methods = [
            ch.stream_stream(STREAM_METHOD, request_serializer=None, response_deserializer=pb.DetectResponse.FromString)
            for ch in self.channels
        ]
        self.streams: list[_Stream | None] = [None] * cfg.concurrency
        self.seq = 0

    def _open(self, k: int) -> _Stream:
        s = self.streams[k]
        if s is None:
            s = self.streams[k] = _Stream(self.methods[k % len(self.methods)])
        return s

    def _next_payload(self, i: int) -> tuple[int, bytes]:
        self.seq += 1
        return self.seq, with_sequence(self.payloads[i % len(self.payloads)], self.seq)

    async def request(self, worker: int, i: int) -> str:
        """Closed loop: one frame on this worker's stream, then wait for its answer."""
        s = self._open(worker)
        seq, payload = self._next_payload(i)
        self.frames.sent += 1
        written = time.perf_counter()
        try:
            await s.call.write(payload)
            resp = await asyncio.wait_for(s.call.read(), self.cfg.timeout_s)
        except TimeoutError:
            self._drop(worker)
            self.frames.unanswered += 1
            return "timeout"
        except grpc.RpcError as exc:
            status = await _call_status(s.call, exc)
            self._drop(worker)
            self.frames.unanswered += 1
            return status
        if resp is grpc.aio.EOF:
            self._drop(worker)
            self.frames.unanswered += 1
            return "stream_closed"
        if resp.sequence != seq:
            self._drop(worker)
            self.frames.unanswered += 1
            self.frames.unexpected += 1
            return "out_of_order"
        self.frames.answered(written, time.perf_counter(), self.deadline_s)
        # A frame's own error (refused, past its deadline, invalid): counted by its code; the stream goes on.
        return _frame_status(resp) or "OK"

    def _drop(self, k: int) -> None:
        s = self.streams[k]
        if s is not None:
            s.call.cancel()
        self.streams[k] = None

    # Open loop: arrivals are queued onto the streams round-robin; one reader per stream matches
    # answers (in order) to their frames' scheduled times.
    async def open_loop(self, schedule: asyncio.Queue[tuple[int, float] | None], record: RecordFn, k: int) -> None:
        timeout = self.cfg.timeout_s
        s = self._open(k)
        reader = asyncio.create_task(self._read_all(s, record, timeout))
        while (item := await schedule.get()) is not None:
            if reader.done():
                # The stream failed (its reader recorded every frame it owed): the next frame opens a new one.
                self._drop(k)
                s = self._open(k)
                reader = asyncio.create_task(self._read_all(s, record, timeout))
            i, scheduled = item
            seq, payload = self._next_payload(i)
            # Appended before the write: if the write fails, the reader (which drains ``pending``
            # when the stream ends) records this frame with the stream's status.
            s.pending.append((seq, scheduled, time.perf_counter()))
            self.frames.sent += 1
            with contextlib.suppress(grpc.RpcError, asyncio.InvalidStateError):
                await s.call.write(payload)
        with contextlib.suppress(grpc.RpcError, asyncio.InvalidStateError):
            await s.call.done_writing()
        _, late = await asyncio.wait([reader], timeout=timeout + 1.0)
        for t in late:
            t.cancel()
            await asyncio.wait([t])
        self._drop(k)

    async def _read_all(self, s: _Stream, record: RecordFn, timeout: float) -> None:
        status = "stream_closed"
        try:
            while True:
                resp = await s.call.read()
                now = time.perf_counter()
                if resp is grpc.aio.EOF:
                    break
                if not any(p[0] == resp.sequence for p in s.pending):
                    self.frames.unexpected += 1  # a duplicate, or a frame never sent: nothing waits for it
                    continue
                while s.pending[0][0] != resp.sequence:
                    _, t, _ = s.pending.popleft()
                    self.frames.unanswered += 1
                    record(t, "out_of_order", now)
                _, t, written = s.pending.popleft()
                self.frames.answered(written, now, self.deadline_s)
                # A frame's own error is counted by its code; an answer later than --timeout counts as one.
                record(t, _frame_status(resp) or ("OK" if now - t <= timeout else "timeout"), now)
        except grpc.RpcError as exc:
            status = await _call_status(s.call, exc)
        except asyncio.CancelledError:
            status = "timeout"
        now = time.perf_counter()
        while s.pending:
            _, t, _ = s.pending.popleft()
            self.frames.unanswered += 1
            record(t, status, now)

    async def close(self) -> None:
        # End the streams as a client should (half-close, then the server's OK), not by cancelling them.
        async def finish(s: _Stream) -> None:
            with contextlib.suppress(grpc.RpcError, asyncio.InvalidStateError, TimeoutError):
                await s.call.done_writing()
                await asyncio.wait_for(s.call.read(), 2.0)

        await asyncio.gather(*(finish(s) for s in self.streams if s is not None))
        for k in range(len(self.streams)):
            self._drop(k)
        for ch in self.channels:
            await ch.close()


Sender = HttpSender | GrpcUnarySender | GrpcStreamSender


def make_sender(cfg: LoadConfig, frames: list[Frame]) -> Sender:
    if cfg.transport == "http":
        return HttpSender(cfg, frames)
    if cfg.transport == "grpc":
        return GrpcUnarySender(cfg, frames)
    return GrpcStreamSender(cfg, frames)
