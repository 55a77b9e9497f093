"""``grasp-loadtest``: latency percentiles, throughput and errors of a grasp server under load.

    grasp-loadtest --target http://127.0.0.1:8000 --concurrency 4 --duration 10
    grasp-loadtest --target grpc://127.0.0.1:50051 --stream --concurrency 2 --duration 10
    grasp-loadtest --target http://127.0.0.1:8000 --concurrency 8 --duration 10 --rate 50 --json out.json
    grasp-loadtest --target grpc://127.0.0.1:50051 --concurrency 1 --duration 5 --sweep 1,2,4,8 --json sweep.json

Closed loop (the default): ``--concurrency`` workers each send a request,
wait for its answer and send the next. Open loop (``--rate R``): requests
arrive on a fixed schedule of R per second whatever the server does, and each
latency counts from the request's scheduled time, so an overloaded server
shows as latency and errors, not as a client that quietly slowed down (no
coordinated omission). ``--concurrency`` is then the number of connections
(HTTP keep-alive pool, gRPC channels) or streams (``--stream``) the
arrivals are spread over; HTTP opens more connections as needed, up to
``--max-inflight``.

Payloads are the real frames under ``--data`` (Cornell or Jacquard layout),
sent over HTTP as their own PNG + TIFF bytes, or generated synthetic
640 x 480 frames (PNG + 16-bit PNG depth); over gRPC raw pixels by default
(``--encoding encoded`` for the files' bytes). Each body is built once, before
the run, so the client's encoding cost is not in the measurement. A warm-up
(``--warmup``, not counted) precedes the measured ``--duration``; requests
still in flight at its end are waited for (each has a ``--timeout``) so that
every request sent is counted: ``sent == answered + errors``.

The result keys (``--json OUT``) are documented in :mod:`grasp_client.loadstats`.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import functools
import json
import math
import random
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import grpc
import grpc.aio
import httpx

from grasp_client.frames import Frame, dataset_frames, synthetic_frame
from grasp_client.grpc_gen.grasp.v1 import grasp_pb2 as pb
from grasp_client.grpc_transport import CHANNEL_OPTIONS, grpc_address
from grasp_client.grpc_transport import build_request as grpc_request
from grasp_client.http_transport import BODIES, GRASP_PATH, DetectOptions, encode_body
from grasp_client.http_transport import build_request as http_request
from grasp_client.loadstats import OK_STATUSES, Recorder, format_sweep_table, format_table, latency_summary, summarize

TARGET_SCHEMES = ("http://", "grpc://")
ENCODINGS = ("raw", "encoded")
ARRIVALS = ("uniform", "poisson")
DETECT_METHOD = "/grasp.v1.GraspDetector/Detect"
STREAM_METHOD = "/grasp.v1.GraspDetector/StreamDetect"

RecordFn = Callable[[float, str, float], None]


@dataclass(frozen=True)
class LoadConfig:
    target: str
    concurrency: int = 1
    duration_s: float = 10.0
    rate: float | None = None
    stream: bool = False
    warmup_s: float = 1.0
    timeout_s: float = 10.0
    data: Path | None = None
    max_payloads: int = 16
    encoding: str = "raw"
    http_body: str = "multipart"
    top_k: int = 5
    max_inflight: int = 1024
    arrival: str = "uniform"
    seed: int = 0
    quiet: bool = False

    @property
    def transport(self) -> str:
        if self.target.startswith("http://"):
            return "http"
        return "grpc-stream" if self.stream else "grpc"

    @property
    def mode(self) -> str:
        return "open" if self.rate is not None else "closed"


# --------------------------------------------------------------------------- payloads


@functools.lru_cache(maxsize=4)
def _synthetic_frames(seed: int, n: int) -> tuple[Frame, ...]:
    # Kept (with their encoded bytes) across the runs of a sweep: making and encoding them takes a while.
    return tuple(synthetic_frame(seed + i) for i in range(n))


def load_frames(cfg: LoadConfig) -> tuple[list[Frame], str]:
    if cfg.data is not None:
        frames = dataset_frames(cfg.data, cfg.max_payloads)
        what = f"{len(frames)} real frames from {cfg.data}"
    else:
        frames = list(_synthetic_frames(cfg.seed, min(cfg.max_payloads, 8)))
        what = f"{len(frames)} synthetic 640x480 frames"
    if cfg.transport == "http":
        what += ", multipart " if cfg.http_body == "multipart" else ", JSON base64 "
        what += "PNG RGB + TIFF/PNG depth" if cfg.data is not None else "PNG RGB + 16-bit PNG depth"
    else:
        what += ", raw pixels" if cfg.encoding == "raw" else ", encoded PNG + TIFF/PNG"
    return frames, what


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def with_sequence(serialized: bytes, sequence: int) -> bytes:
    """A serialized ``DetectRequest`` with its ``sequence`` (field 7, varint) set.

    Protobuf parsers keep the last value of a repeated singular field, so
    appending the field sets it without re-serializing megabytes of pixels per frame."""
    return serialized + b"\x38" + _varint(sequence)


# --------------------------------------------------------------------------- senders


def _http_status_of(exc: httpx.HTTPError) -> str:
    if isinstance(exc, httpx.TimeoutException):
        return "timeout"
    if isinstance(exc, httpx.ConnectError):
        return "connect_error"
    return "transport_error"


class HttpSender:
    """Pre-encoded ``POST /v1/grasp`` bodies over one pooled ``httpx.AsyncClient``."""

    def __init__(self, cfg: LoadConfig, frames: list[Frame]) -> None:
        opts = DetectOptions(top_k=cfg.top_k)
        self.bodies = [encode_body(http_request(f, opts, cfg.http_body)) for f in frames]
        max_conn = cfg.concurrency if cfg.mode == "closed" else max(cfg.concurrency, cfg.max_inflight)
        limits = httpx.Limits(max_connections=max_conn, max_keepalive_connections=max_conn)
        self.client = httpx.AsyncClient(base_url=cfg.target, limits=limits, timeout=httpx.Timeout(cfg.timeout_s))

    async def request(self, worker: int, i: int) -> str:
        body, ctype = self.bodies[i % len(self.bodies)]
        try:
            resp = await self.client.post(GRASP_PATH, content=body, headers={"content-type": ctype})
        except httpx.HTTPError as exc:
            return _http_status_of(exc)
        return str(resp.status_code)

    async def close(self) -> None:
        await self.client.aclose()


def _channel(cfg: LoadConfig) -> grpc.aio.Channel:
    # A local subchannel pool gives each channel its own TCP connection (grpc shares them by default).
    options = [*CHANNEL_OPTIONS, ("grpc.use_local_subchannel_pool", 1)]
    return grpc.aio.insecure_channel(grpc_address(cfg.target), options=options)


def _grpc_payloads(cfg: LoadConfig, frames: list[Frame]) -> list[bytes]:
    opts = DetectOptions(top_k=cfg.top_k)
    return [grpc_request(f, opts, cfg.encoding).SerializeToString() for f in frames]


def _rpc_status(exc: grpc.RpcError) -> str:
    code = exc.code() if hasattr(exc, "code") else None
    return code.name if code is not None else "UNKNOWN"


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
    """One ``StreamDetect`` call with its unanswered frames: ``(sequence, scheduled time)``."""

    def __init__(self, method: Any) -> None:
        self.call = method()
        self.pending: deque[tuple[int, float]] = deque()


class GrpcStreamSender:
    """``--concurrency`` concurrent ``StreamDetect`` streams; a stream that fails is reopened."""

    def __init__(self, cfg: LoadConfig, frames: list[Frame]) -> None:
        self.cfg = cfg
        self.payloads = _grpc_payloads(cfg, frames)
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
        try:
            await s.call.write(payload)
            resp = await asyncio.wait_for(s.call.read(), self.cfg.timeout_s)
        except TimeoutError:
            self._drop(worker)
            return "timeout"
        except grpc.RpcError as exc:
            self._drop(worker)
            return _rpc_status(exc)
        if resp is grpc.aio.EOF:
            self._drop(worker)
            return "stream_closed"
        if resp.sequence != seq:
            self._drop(worker)
            return "out_of_order"
        return "OK"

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
            s.pending.append((seq, scheduled))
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
                while s.pending and s.pending[0][0] != resp.sequence:
                    _, t = s.pending.popleft()
                    record(t, "out_of_order", now)
                if not s.pending:
                    continue
                _, t = s.pending.popleft()
                # The stream has no per-frame deadline: an answer later than --timeout counts as one.
                record(t, "OK" if now - t <= timeout else "timeout", now)
        except grpc.RpcError as exc:
            status = _rpc_status(exc)
        except asyncio.CancelledError:
            status = "timeout"
        now = time.perf_counter()
        while s.pending:
            _, t = s.pending.popleft()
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


# --------------------------------------------------------------------------- the run


class Progress:
    """The live progress line (stderr): phase, sent, answered, errors, and the last second's rate and latency."""

    def __init__(self, cfg: LoadConfig, rec: Recorder) -> None:
        self.cfg, self.rec = cfg, rec
        self.tty = sys.stderr.isatty()
        self._seen = 0
        self._last = time.perf_counter()

    def tick(self, phase: str, elapsed: float, total: float, inflight: int) -> None:
        now = time.perf_counter()
        lat = self.rec.ok_latencies[self._seen :]
        self._seen = len(self.rec.ok_latencies)
        rps = len(lat) / max(now - self._last, 1e-9)
        self._last = now
        summ = latency_summary(lat)
        lat_s = f"p50 {summ['p50']:.1f} ms p99 {summ['p99']:.1f} ms" if summ else "p50 - p99 -"
        r = self.rec
        line = (
            f"{phase} {elapsed:5.1f}/{total:g} s | sent {r.sent} ok {r.answered} err {r.sent - r.answered} | "
            f"{rps:6.1f} req/s | {lat_s} | in flight {inflight}"
        )
        if self.tty:
            sys.stderr.write("\r\x1b[2K" + line)
        else:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()

    def done(self) -> None:
        if self.tty:
            sys.stderr.write("\n")


async def run_load(cfg: LoadConfig, frames: list[Frame] | None = None, payload: str | None = None) -> dict[str, Any]:
    """One load test; returns the result document (the ``--json`` keys)."""
    if frames is None:
        frames, payload = load_frames(cfg)
    sender = make_sender(cfg, frames)
    rec = Recorder()
    warm = Recorder()
    t0 = time.perf_counter()
    window_start = t0 + cfg.warmup_s
    window_end = window_start + cfg.duration_s
    inflight = 0

    def record(scheduled: float, status: str, done: float) -> None:
        (rec if scheduled >= window_start else warm).record(status, done - scheduled, done)

    async def closed_worker(w: int) -> None:
        nonlocal inflight
        i = w
        while (start := time.perf_counter()) < window_end:
            inflight += 1
            status = await sender.request(w, i)
            inflight -= 1
            record(start, status, time.perf_counter())
            i += cfg.concurrency

    tasks: set[asyncio.Task[None]] = set()

    async def one(scheduled: float, i: int) -> None:
        nonlocal inflight
        inflight += 1
        try:
            status = await sender.request(-1, i)
        finally:
            inflight -= 1
        record(scheduled, status, time.perf_counter())

    rng = random.Random(cfg.seed)

    async def scheduler(queues: list[asyncio.Queue[tuple[int, float] | None]] | None) -> None:
        assert cfg.rate is not None
        k, due = 0, t0
        while due < window_end:
            delay = due - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            if queues is not None:
                queues[k % len(queues)].put_nowait((k, due))
            elif inflight >= cfg.max_inflight:
                # Past the cap the client would only measure itself; the arrival counts as an error.
                record(due, "client_overflow", time.perf_counter())
            else:
                task = asyncio.create_task(one(due, k))
                tasks.add(task)
                task.add_done_callback(tasks.discard)
            k += 1
            # Uniform arrivals from the index (summing gaps would drift by rounding); Poisson by its gaps.
            due = due + rng.expovariate(cfg.rate) if cfg.arrival == "poisson" else t0 + k / cfg.rate
        if queues is not None:
            for q in queues:
                q.put_nowait(None)

    progress = None if cfg.quiet else Progress(cfg, rec)

    def in_flight() -> int:
        if isinstance(sender, GrpcStreamSender) and cfg.mode == "open":
            return sum(len(s.pending) for s in sender.streams if s is not None)
        return inflight

    async def ticker() -> None:
        while True:
            await asyncio.sleep(1.0 if progress is None or not progress.tty else 0.5)
            now = time.perf_counter()
            if progress is not None:
                if now < window_start:
                    progress.tick("warm-up", now - t0, cfg.warmup_s, in_flight())
                elif now < window_end:
                    progress.tick("measure", now - window_start, cfg.duration_s, in_flight())
                else:
                    progress.tick("drain  ", now - window_start, cfg.duration_s, in_flight())

    tick_task = asyncio.create_task(ticker())
    try:
        if cfg.mode == "closed":
            await asyncio.gather(*(closed_worker(w) for w in range(cfg.concurrency)))
        elif isinstance(sender, GrpcStreamSender):
            queues: list[asyncio.Queue[tuple[int, float] | None]] = [asyncio.Queue() for _ in range(cfg.concurrency)]
            await asyncio.gather(scheduler(queues), *(sender.open_loop(q, record, k) for k, q in enumerate(queues)))
        else:
            await scheduler(None)
            if tasks:
                # Every request carries --timeout; the margin covers the client's own scheduling.
                _, late = await asyncio.wait(set(tasks), timeout=cfg.timeout_s + 2.0)
                for t in late:
                    t.cancel()
                if late:
                    await asyncio.wait(late)
    finally:
        tick_task.cancel()
        if progress is not None:
            progress.done()
        await sender.close()
    return summarize(
        rec,
        window_start=window_start,
        duration_s=cfg.duration_s,
        target=cfg.target,
        transport=cfg.transport,
        mode=cfg.mode,
        concurrency=cfg.concurrency,
        rate=cfg.rate,
        warmup_s=cfg.warmup_s,
        warmup_sent=warm.sent,
        payloads=len(frames),
        payload=payload,
        config={k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()},
    )


# --------------------------------------------------------------------------- sweep plot


def plot_sweep(results: list[dict[str, Any]], path: Path) -> bool:
    """Latency (p50, p99) against throughput, one point per level; ``False`` when matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    over = "rate" if results[0]["mode"] == "open" else "concurrency"
    tput = [r["throughput_rps"] for r in results]
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
    for key, style in (("p50", "o-"), ("p99", "s--")):
        lat = [(r["latency_ms"] or {}).get(key, math.nan) for r in results]
        ax.plot(tput, lat, style, label=key)
    for r, x in zip(results, tput, strict=True):
        y = (r["latency_ms"] or {}).get("p99", math.nan)
        ax.annotate(f"{over[0]}={r[over]:g}", (x, y), textcoords="offset points", xytext=(4, 6), fontsize=8)
    ax.set_xlabel("throughput (answered requests/s)")
    ax.set_ylabel("latency (ms)")
    ax.set_yscale("log")
    from matplotlib.ticker import FuncFormatter

    plain = FuncFormatter(lambda v, _pos: f"{v:g}")  # 20, 50, 100 rather than 2x10^1
    ax.yaxis.set_major_formatter(plain)
    ax.yaxis.set_minor_formatter(plain)
    ax.tick_params(axis="y", which="minor", labelsize=7)
    ax.set_title(f"{results[0]['target']} {results[0]['transport']}: latency vs throughput ({over} sweep)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return True


# --------------------------------------------------------------------------- CLI


def _positive_int(s: str) -> int:
    v = int(s)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {v}")
    return v


def _positive_float(s: str) -> float:
    v = float(s)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {v}")
    return v


def _levels(s: str) -> list[float]:
    try:
        vals = [float(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--sweep takes comma-separated numbers, got {s!r}") from None
    if not vals or any(v <= 0 for v in vals):
        raise argparse.ArgumentTypeError(f"--sweep needs positive levels, got {s!r}")
    return vals


def _target(s: str) -> str:
    if not s.startswith(TARGET_SCHEMES):
        raise argparse.ArgumentTypeError(f"target must start with one of {', '.join(TARGET_SCHEMES)}; got {s!r}")
    host_port = s.split("://", 1)[1].rstrip("/")
    if ":" not in host_port:
        raise argparse.ArgumentTypeError(f"target needs HOST:PORT, got {s!r}")
    return s.rstrip("/")


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="grasp-loadtest",
        description="Load-test a grasp server: latency percentiles, throughput, responses by status.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--target", required=True, type=_target, help="http://HOST:PORT or grpc://HOST:PORT")
    p.add_argument("--stream", action="store_true", help="gRPC StreamDetect: --concurrency concurrent streams")
    p.add_argument("--concurrency", type=_positive_int, default=1, help="closed loop: workers; open loop: connections")
    p.add_argument("--duration", type=_positive_float, default=10.0, help="measured seconds (after the warm-up)")
    p.add_argument("--rate", type=_positive_float, default=None, help="open loop: requests per second")
    p.add_argument("--data", type=Path, default=None, help="Cornell or Jacquard folder (default: synthetic frames)")
    p.add_argument("--json", type=Path, default=None, metavar="OUT", help="write the results as JSON")
    p.add_argument("--warmup", type=float, default=1.0, help="seconds of load before the measurement, not counted")
    p.add_argument("--timeout", type=_positive_float, default=10.0, help="per-request deadline, seconds")
    p.add_argument("--encoding", choices=ENCODINGS, default="raw", help="gRPC image transport")
    p.add_argument("--http-body", choices=BODIES, default="multipart", help="HTTP request body")
    p.add_argument("--top-k", type=_positive_int, default=5)
    p.add_argument("--max-payloads", type=_positive_int, default=16, help="distinct frames cycled through")
    p.add_argument("--max-inflight", type=_positive_int, default=1024, help="open loop: cap on requests in flight")
    p.add_argument("--arrival", choices=ARRIVALS, default="uniform", help="open loop: arrival process")
    p.add_argument(
        "--sweep",
        type=_levels,
        default=None,
        metavar="L1,L2,...",
        help="run once per level: concurrency levels, or rates when --rate is given; writes a PNG",
    )
    p.add_argument("--plot", type=Path, default=None, help="sweep PNG (default: OUT.png beside --json, else sweep.png)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress line")
    return p


def config_from_args(args: argparse.Namespace) -> LoadConfig:
    if args.stream and not args.target.startswith("grpc://"):
        raise SystemExit("grasp-loadtest: --stream needs a grpc:// target")
    if args.data is not None and not args.data.exists():
        raise SystemExit(f"grasp-loadtest: --data {args.data} does not exist")
    return LoadConfig(
        target=args.target,
        concurrency=args.concurrency,
        duration_s=args.duration,
        rate=args.rate,
        stream=args.stream,
        warmup_s=max(0.0, args.warmup),
        timeout_s=args.timeout,
        data=args.data,
        max_payloads=args.max_payloads,
        encoding=args.encoding,
        http_body=args.http_body,
        top_k=args.top_k,
        max_inflight=args.max_inflight,
        arrival=args.arrival,
        seed=args.seed,
        quiet=args.quiet,
    )


async def _run_all(cfg: LoadConfig, levels: list[float] | None) -> list[dict[str, Any]]:
    frames, payload = load_frames(cfg)
    if levels is None:
        return [await run_load(cfg, frames, payload)]
    results = []
    for level in levels:
        c = replace(cfg, rate=level) if cfg.rate is not None else replace(cfg, concurrency=int(level))
        if not cfg.quiet:
            print(f"--- {'rate' if cfg.rate is not None else 'concurrency'} {level:g}", file=sys.stderr)
        results.append(await run_load(c, frames, payload))
    return results


def main(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    results = asyncio.run(_run_all(cfg, args.sweep))
    for r in results:
        print(format_table(r))
        print()
    doc: dict[str, Any]
    if args.sweep is None:
        doc = results[0]
    else:
        print(format_sweep_table(results))
        over = "rate" if cfg.rate is not None else "concurrency"
        doc = {"sweep": over, "levels": results}
        png = args.plot or (args.json.with_suffix(".png") if args.json else Path("sweep.png"))
        if plot_sweep(results, png):
            print(f"wrote {png}")
            doc["plot"] = str(png)
        else:
            print("no sweep PNG: matplotlib is not installed (pip install 'grasp-detect[train]')")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote {args.json}")
    answered = sum(r["answered"] for r in results)
    return 0 if answered > 0 else 1


def cli() -> None:
    sys.exit(main(get_args_parser().parse_args()))


if __name__ == "__main__":
    cli()


__all__ = ["OK_STATUSES", "LoadConfig", "cli", "get_args_parser", "main", "run_load"]
