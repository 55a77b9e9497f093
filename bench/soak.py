"""Overload and soak runs against a real ``grasp-serve`` subprocess (docs/reliability.md).

    python -m bench.soak soak --duration 600            # make soak: 10 min at ~70% of capacity
    python -m bench.soak overload --duration 30         # open loop at ~2x capacity, then recovery

Both first measure the server's capacity with a short closed-loop burst
(``grasp-loadtest``'s own :func:`grasp_client.loadtest.run_load`), so the 2x and 70%
figures adapt to the machine. Load comes from ``client/`` in this process; the
server is a separate process whose resident memory, file descriptors and
threads are sampled with psutil.

Soak mix (shares of the target rate): HTTP multipart 40%, gRPC unary 30%,
gRPC streams 30%; plus, every ``--chaos-interval`` seconds, one stream
cancelled mid-flight and one HTTP client that sends half a request and
disconnects. Printed and (``--json``) written: requests sent / answered /
errors by status for each kind, the RSS slope (MiB per minute, least squares
over the second half of the run), the RSS peak per window (5 min, or a third of
a shorter run: rising peaks are a leak, flat ones swings), stream frames
answered exactly once / not at all / past their deadline (each frame carries the
server's request timeout as its ``deadline_ms``), ``INTERNAL`` answers as the
server counted them and as the clients saw them, and fds and threads at start,
peak and after.
tests/service/test_overload.py and tests/service/test_soak.py run these with CI-sized numbers.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import shutil
import signal
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import grpc.aio
import httpx
import numpy as np
import psutil

from bench.provenance import provenance
from bench.threadcpu import python_thread_names, thread_cpu
from grasp_client.loadtest import LoadConfig, run_load
from service.grpc_gen.grasp.v1 import grasp_pb2 as pb
from service.grpc_gen.grasp.v1 import grasp_pb2_grpc as pb_grpc
from service.livestats import buckets_from_metrics_text, quantile_bucket
from service.memtrace import read_dumps
from testsupport.launcher import ServeProcess

REPO = Path(__file__).resolve().parents[1]

#: The OS name of the threads of gRPC's C-core pool (its work-stealing thread pool).
GRPC_POOL_THREAD = "event_engine"
#: How many threads that pool may keep beyond its start count. It adds one when its threads stay busy,
#: and reclaims one only after 20 s idle and never below its reserve (kIdleThreadLimit and the lifeguard in
#: grpc's src/core/lib/event_engine/thread_pool/work_stealing_thread_pool.cc). The CI soak, in a fresh
#: clone's `make test`, once ended with one more than it started with, still 30 s after the load. A thread
#: leaked per request, per cancelled stream or per disconnect would add dozens.
GRPC_POOL_SLACK = 2


class Server(ServeProcess):
    """``grasp-serve`` on free ports (testsupport/launcher.py), at ``nice`` 5, with its memory, fds and threads sampled.

    ``env`` sets ``GRASP_*`` settings. Client and server share the cores: a server at a lower priority cannot
    starve the load generator, whose lag would otherwise count as the server's latency (open-loop latency
    runs from the schedule).
    """

    def __init__(self, model: Path | None, env: dict[str, str], nice: int = 5, tracemalloc_frames: int = 0) -> None:
        # tracemalloc_frames > 0: the server traces its Python allocations (service/memtrace.py), see memtrace_dump.
        self.memtrace_file: Path | None = None
        if tracemalloc_frames > 0:
            self.memtrace_file = Path(tempfile.mkdtemp(prefix="soak-tracemalloc-")) / "dumps.jsonl"
            env = {
                **env,
                "GRASP_TRACEMALLOC_FRAMES": str(tracemalloc_frames),
                "GRASP_TRACEMALLOC_FILE": str(self.memtrace_file),
            }
        super().__init__(model, env=env, nice=nice)
        self.start()
        self.ps = psutil.Process(self.pid)

    async def memtrace_dump(self, label: str, t_s: float, timeout_s: float = 120.0) -> dict[str, Any]:
        """Ask the traced server for a dump (SIGUSR1) and return it once written, with ``label`` and ``t_s``.

        The server writes it on a thread of its own while it goes on serving; this waits without blocking the load.
        """
        assert self.memtrace_file is not None, "the server was started without tracemalloc_frames"
        before = len(read_dumps(self.memtrace_file))
        self.signal(signal.SIGUSR1)
        give_up = time.monotonic() + timeout_s
        while len(dumps := read_dumps(self.memtrace_file)) <= before:
            if time.monotonic() > give_up:
                raise RuntimeError(f"no tracemalloc dump {before + 1} in {timeout_s:g} s: {self.tail()}")
            await asyncio.sleep(0.1)
        return {"label": label, "t_s": round(t_s, 1), **dumps[before]}

    def sample(self) -> dict[str, float]:
        """RSS, fds, and threads: the server's own, and gRPC's C-core pool (``event_engine``) apart."""
        threads = thread_cpu(self.pid)
        grpc_pool = sum(comm == GRPC_POOL_THREAD for comm, _ in threads.values())
        return {
            "rss_mib": self.ps.memory_info().rss / 2**20,
            "fds": self.ps.num_fds(),
            "threads": len(threads) - grpc_pool,
            "grpc_pool_threads": grpc_pool,
        }

    def inventory(self) -> dict[str, dict[str, int]]:
        """What the fds point at (``socket``, ``pipe``, ``anon_inode:[eventfd]``, a path) and the threads by
        name, each counted: compared before and after a run, it says what did not come back."""
        fds: Counter[str] = Counter()
        with contextlib.suppress(OSError):
            for fd in os.listdir(f"/proc/{self.pid}/fd"):
                with contextlib.suppress(OSError):
                    fds[os.readlink(f"/proc/{self.pid}/fd/{fd}").split(":[")[0]] += 1
        names = python_thread_names(self.pid)
        threads = Counter(
            names[tid].rstrip("0123456789") if tid in names else f"native {comm}"
            for tid, (comm, _) in thread_cpu(self.pid).items()
        )
        return {"fds": dict(fds), "threads": dict(threads)}

    def stop(self, timeout: float = 60.0) -> int:
        rc = super().stop(timeout)
        if self.memtrace_file is not None:  # the dumps are in the result by now
            shutil.rmtree(self.memtrace_file.parent, ignore_errors=True)
        return rc


def _cfg(target: str, **kw: Any) -> LoadConfig:
    return LoadConfig(target=target, quiet=True, warmup_s=kw.pop("warmup_s", 0.5), **kw)


async def capacity(target: str, duration_s: float = 4.0, concurrency: int = 8) -> dict[str, Any]:
    """Closed-loop burst: the answered requests per second is the capacity."""
    return await run_load(_cfg(target, concurrency=concurrency, duration_s=duration_s, timeout_s=10.0))


async def latency_probe(target: str, duration_s: float = 2.0) -> dict[str, Any]:
    """One request at a time: the unloaded latency."""
    return await run_load(_cfg(target, concurrency=1, duration_s=duration_s, warmup_s=0.2, timeout_s=10.0))


# --------------------------------------------------------------------------- overload


Counts = dict[str, dict[str, float]]


def server_counts(server: ServeProcess) -> Counts:
    """Requests the server has finished, by ``protocol method`` and status (``grasp_request_duration_seconds``):
    what the server did, whatever the load generator saw."""
    out: Counts = {}
    for name, labels, value in server.metric_samples():
        if name == "grasp_request_duration_seconds_count" and value:
            key = f"{labels['protocol']} {labels['method']}"
            out.setdefault(key, {})[labels["status"]] = value
    return out


def counts_between(before: Counts, after: Counts) -> dict[str, dict[str, int]]:
    """``after - before`` of :func:`server_counts`, zeros left out."""
    out: dict[str, dict[str, int]] = {}
    for key, statuses in after.items():
        for status, n in statuses.items():
            if d := round(n - before.get(key, {}).get(status, 0.0)):
                out.setdefault(key, {})[status] = d
    return out


def max_inflight(rate: float, timeout_s: float) -> int:
    """A cap on the load generator's requests in flight that an open loop at ``rate`` cannot reach while the server
    answers within ``timeout_s`` (every request ends by then: answered, refused or timed out; the timeout bounds
    the whole request), with a margin for the generator's own lag on shared cores. Past it the generator would
    count ``client_overflow``: a fault of the harness, not of the server."""
    return max(1024, int(2 * rate * (timeout_s + 1.0)) + 64)


def server_quantile(http: str, q: float, methods: tuple[str, ...] = ("POST /v1/grasp",), ok: str = "200") -> float:
    """Upper bucket bound (seconds) of the ``q`` quantile of the server's own request-duration histogram
    (from the first byte seen to the last byte sent), for answers with status ``ok`` (service.livestats)."""
    bounds, cumulative = buckets_from_metrics_text(httpx.get(http + "/metrics", timeout=10).text, methods, ok)
    bound = quantile_bucket(q, bounds, cumulative)
    return float("nan") if bound is None else bound


async def overload(server: Server, duration_s: float, factor: float, deadline_s: float) -> dict[str, Any]:
    base = await latency_probe(server.http)
    cap = await capacity(server.http)
    rate = max(2.0, factor * cap["throughput_rps"])
    # Client timeout past the server's own deadline: a request still unanswered then counts as hung ("timeout").
    timeout_s = deadline_s + 3.0
    kw: dict[str, Any] = {"duration_s": duration_s, "timeout_s": timeout_s, "warmup_s": 0.0}
    # The server counts a request once its answer is sent, a moment after the client has it: let the probes'
    # last answers be counted before the snapshot, and the load's after it (else a few land on the wrong side).
    await asyncio.sleep(1.0)
    before = server_counts(server)
    # HTTP at factor x capacity, and gRPC unary on top at a quarter of that: both protocols see the overload.
    res, res_grpc = await asyncio.gather(
        run_load(_cfg(server.http, concurrency=16, rate=rate, max_inflight=max_inflight(rate, timeout_s), **kw)),
        run_load(_cfg(server.grpc, concurrency=2, rate=rate / 4, max_inflight=max_inflight(rate / 4, timeout_s), **kw)),
    )
    t_end = time.perf_counter()
    # The load generator's requests ended before these counts: each had an answer, or its timeout, by then.
    await asyncio.sleep(1.0)
    by_server = counts_between(before, server_counts(server))
    server_p99 = server_quantile(server.http, 0.99)
    recovery: list[dict[str, Any]] = []
    recovered_after = None
    p50_base = base["latency_ms"]["p50"]
    for _ in range(10):
        probe = await latency_probe(server.http, duration_s=1.0)
        recovery.append(probe)
        if probe["errors"] == 0 and probe["latency_ms"]["p50"] <= 2.0 * p50_base + 10.0:
            recovered_after = time.perf_counter() - t_end
            break
    return {
        "capacity_rps": cap["throughput_rps"],
        "rate_rps": rate,
        "baseline_p50_ms": p50_base,
        "load": res,
        "load_grpc": res_grpc,
        "server_p99_s": server_p99,
        "server_counts": by_server,
        "recovered_after_s": recovered_after,
        "recovery_p50_ms": [r["latency_ms"]["p50"] if r["latency_ms"] else None for r in recovery],
    }


# --------------------------------------------------------------------------- soak


@dataclass
class Chaos:
    cancelled_streams: int = 0
    disconnects: int = 0
    errors: list[str] = field(default_factory=list)


async def _cancel_a_stream(addr: str, req: pb.DetectRequest) -> None:
    async with grpc.aio.insecure_channel(addr) as ch:
        call = pb_grpc.GraspDetectorStub(ch).StreamDetect()
        for i in range(3):
            req.sequence = i
            await call.write(req)
        await call.read()  # one answer, then walk away with two in flight
        call.cancel()


async def _disconnect_mid_request(http: str, body: bytes, ctype: str) -> None:
    host, port = http.removeprefix("http://").split(":")
    _reader, writer = await asyncio.open_connection(host, int(port))
    head = (
        f"POST /v1/grasp HTTP/1.1\r\nHost: {host}\r\nContent-Type: {ctype}\r\nContent-Length: {len(body)}\r\n\r\n"
    ).encode()
    writer.write(head + body[: len(body) // 2])
    await writer.drain()
    await asyncio.sleep(0.05)
    writer.close()
    with contextlib.suppress(ConnectionError):
        await writer.wait_closed()


async def chaos(server: Server, duration_s: float, interval_s: float, out: Chaos) -> None:
    from grasp_client.frames import synthetic_frame
    from grasp_client.grpc_transport import build_request
    from grasp_client.http_transport import DetectOptions, encode_body
    from grasp_client.http_transport import build_request as http_request

    frame = synthetic_frame(seed=7)
    req = build_request(frame, DetectOptions(), "raw")
    body, ctype = encode_body(http_request(frame, DetectOptions(), "multipart"))
    end = time.perf_counter() + duration_s
    while time.perf_counter() < end:
        try:
            await _cancel_a_stream(server.grpc_addr, req)
            out.cancelled_streams += 1
            await _disconnect_mid_request(server.http, body, ctype)
            out.disconnects += 1
        except Exception as exc:  # reported, and fails the soak
            out.errors.append(repr(exc))
        await asyncio.sleep(interval_s)


def rss_window_s(duration_s: float) -> float:
    """The RSS windows' length: 5 min, or a third of a shorter run."""
    return min(300.0, duration_s / 3.0)


def window_peaks(samples: list[tuple[float, dict[str, float]]], duration_s: float) -> tuple[float, list[float]]:
    """``(window_s, [RSS peak of each window])``: windows of :func:`rss_window_s`."""
    window = rss_window_s(duration_s)
    peaks: dict[int, float] = {}
    for t, s in samples:
        k = min(int(t // window), max(0, round(duration_s / window) - 1))
        peaks[k] = max(peaks.get(k, 0.0), s["rss_mib"])
    return window, [round(peaks[k], 1) for k in sorted(peaks)]


def internal_answers(counts: dict[str, dict[str, int]]) -> int:
    """Server faults among ``counts`` (:func:`counts_between`): gRPC ``INTERNAL`` (calls and frames) and HTTP 5xx
    other than 503 / 504."""
    return sum(
        n
        for key, statuses in counts.items()
        for status, n in statuses.items()
        if status == "INTERNAL" or (status.startswith("5") and status not in ("503", "504"))
    )


def _difference(before: dict[str, int], after: dict[str, int]) -> dict[str, int]:
    return {k: after.get(k, 0) - before.get(k, 0) for k in {*before, *after} if after.get(k, 0) != before.get(k, 0)}


async def soak(
    server: Server,
    duration_s: float,
    load: float,
    interval_s: float,
    chaos_interval_s: float,
    deadline_ms: int = 2000,
    memtrace_interval_s: float | None = None,
) -> dict[str, Any]:
    """``deadline_ms``: the server's ``request_timeout_ms`` (every stream frame's deadline).

    A server started with ``tracemalloc_frames`` is asked for a tracemalloc dump (:meth:`Server.memtrace_dump`)
    when the load starts, every ``memtrace_interval_s`` of it (default: at each RSS window's end), when it ends and
    once idle again; they are the result's ``tracemalloc``."""
    cap = await capacity(server.http)
    rate = max(3.0, load * cap["throughput_rps"])
    # Start counts after a warm-up at the soak's own mix: pools and arenas have grown to their working size.
    await asyncio.gather(
        run_load(_cfg(server.http, concurrency=4, duration_s=2.0, rate=0.4 * rate)),
        run_load(_cfg(server.grpc, concurrency=2, duration_s=2.0, rate=0.3 * rate)),
        run_load(_cfg(server.grpc, concurrency=2, duration_s=2.0, rate=0.3 * rate, stream=True)),
    )
    traced = server.memtrace_file is not None
    trace_every = memtrace_interval_s or rss_window_s(duration_s)
    dumps = [await server.memtrace_dump("start", 0.0)] if traced else []
    await asyncio.sleep(1.0)  # (also lets the dump's thread end before the start counts)
    start = server.sample()
    start_inventory = server.inventory()
    samples: list[tuple[float, dict[str, float]]] = []
    t0 = time.perf_counter()

    async def tracing() -> None:
        k = 1
        # The last window's end is the load's end, dumped after it.
        while k * trace_every < duration_s - 1.0:
            await asyncio.sleep(max(0.0, t0 + k * trace_every - time.perf_counter()))
            dumps.append(await server.memtrace_dump(f"t={k * trace_every:g}s", time.perf_counter() - t0))
            k += 1

    async def sampler() -> None:
        while True:
            samples.append((time.perf_counter() - t0, server.sample()))
            await asyncio.sleep(interval_s)

    sampling = asyncio.create_task(sampler())
    trace_task = asyncio.create_task(tracing()) if traced else None
    ch = Chaos()
    kw = {"duration_s": duration_s, "warmup_s": 0.0, "timeout_s": 10.0}
    counts_before = server_counts(server)
    results = await asyncio.gather(
        run_load(_cfg(server.http, concurrency=4, rate=0.4 * rate, **kw)),
        run_load(_cfg(server.grpc, concurrency=2, rate=0.3 * rate, **kw)),
        # Each frame carries the server's own deadline, so the client can count answers past it.
        run_load(_cfg(server.grpc, concurrency=2, rate=0.3 * rate, stream=True, deadline_ms=deadline_ms, **kw)),
        chaos(server, duration_s, chaos_interval_s, ch),
    )
    sampling.cancel()
    if trace_task is not None:
        trace_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await trace_task
        dumps.append(await server.memtrace_dump("load_end", time.perf_counter() - t0))
    served = counts_between(counts_before, server_counts(server))

    # Idle again: connections closed, pools idle. Counts must come back to where they started (gRPC's own
    # pool to within GRPC_POOL_SLACK). Up to 30 s, past gRPC's 20 s idle-thread limit; it stops once they are.
    def back(now: dict[str, float]) -> bool:
        return (
            now["fds"] <= start["fds"]
            and now["threads"] <= start["threads"]
            and now["grpc_pool_threads"] <= start["grpc_pool_threads"] + GRPC_POOL_SLACK
        )

    after = server.sample()
    for _ in range(120):
        if back(after):
            break
        await asyncio.sleep(0.25)
        after = server.sample()
    # What is left over, by fd kind and thread name, for the failure message.
    not_back = None
    if not back(after):
        now = server.inventory()
        not_back = {part: _difference(start_inventory[part], now[part]) for part in ("fds", "threads")}
    if traced:
        dumps.append(await server.memtrace_dump("after", time.perf_counter() - t0))
    t = np.array([s[0] for s in samples])
    rss = np.array([s[1]["rss_mib"] for s in samples])
    half = t >= t[-1] / 2 if len(t) else t.astype(bool)
    slope = float(np.polyfit(t[half], rss[half], 1)[0] * 60.0) if half.sum() >= 3 else float("nan")
    # Peak of the second half over peak of the first: a leak keeps raising the peak; allocator noise
    # (RSS swings of +-10 MiB as arenas are trimmed and refilled) does not.
    growth = float(rss[half].max() - rss[~half].max()) if half.any() and (~half).any() else float("nan")
    by_kind = {}
    for name, r in zip(("http", "grpc_unary", "grpc_stream"), results[:3], strict=True):
        by_kind[name] = {k: r[k] for k in ("sent", "answered", "errors", "by_status", "throughput_rps")}
        by_kind[name]["p99_ms"] = (r["latency_ms"] or {}).get("p99")
    window_s, peaks = window_peaks(samples, duration_s)
    client_internal = sum(k["by_status"].get("INTERNAL", 0) + k["by_status"].get("500", 0) for k in by_kind.values())
    return {
        "capacity_rps": cap["throughput_rps"],
        "rate_rps": rate,
        "duration_s": duration_s,
        "requests": by_kind,
        "cancelled_streams": ch.cancelled_streams,
        "disconnects": ch.disconnects,
        "chaos_errors": ch.errors,
        "rss_mib": {"start": start["rss_mib"], "end": after["rss_mib"], "max": float(rss.max()) if len(rss) else None},
        "rss_slope_mib_per_min": slope,
        "rss_peak_growth_second_half_mib": growth,
        "rss_window_s": window_s,
        "rss_window_peaks_mib": peaks,
        "stream_frames": results[2]["stream_frames"],
        "frame_deadline_ms": deadline_ms,
        "internal": {"server": internal_answers(served), "clients": client_internal},
        "server_counts": served,
        "fds": {"start": start["fds"], "max": max(s[1]["fds"] for s in samples), "after": after["fds"]},
        "threads": {"start": start["threads"], "max": max(s[1]["threads"] for s in samples), "after": after["threads"]},
        "grpc_pool_threads": {
            "start": start["grpc_pool_threads"],
            "max": max(s[1]["grpc_pool_threads"] for s in samples),
            "after": after["grpc_pool_threads"],
            "slack": GRPC_POOL_SLACK,
        },
        "not_back": not_back,
        "samples": [{"t": round(a, 1), **b} for a, b in samples],
        **({"tracemalloc": {"interval_s": trace_every, "dumps": dumps}} if traced else {}),
    }


def print_soak(r: dict[str, Any]) -> None:
    print(
        f"capacity {r['capacity_rps']:.1f} req/s (closed-loop burst); soak at {r['rate_rps']:.1f} req/s "
        f"for {r['duration_s']:g} s"
    )
    for name, k in r["requests"].items():
        print(
            f"  {name:12s} sent {k['sent']:6d}  answered {k['answered']:6d}  errors {k['errors']:4d}  "
            f"p99 {k['p99_ms'] or float('nan'):.1f} ms  {k['by_status']}"
        )
    print(
        f"  cancelled streams {r['cancelled_streams']}, mid-request disconnects {r['disconnects']}, "
        f"chaos errors {len(r['chaos_errors'])}"
    )
    m = r["rss_mib"]
    print(
        f"  RSS start {m['start']:.1f} MiB, max {m['max']:.1f}, end {m['end']:.1f}; "
        f"slope over the second half {r['rss_slope_mib_per_min']:+.2f} MiB/min, "
        f"peak growth first half -> second half {r['rss_peak_growth_second_half_mib']:+.1f} MiB"
    )
    print(
        f"  RSS peak per {r['rss_window_s']:g} s window: "
        + ", ".join(f"{p:.1f}" for p in r["rss_window_peaks_mib"])
        + " MiB (rising: a leak; flat: swings)"
    )
    sf = r["stream_frames"]
    print(
        f"  stream frames sent {sf['sent']}: answered exactly once {sf['answered_once']}, unanswered "
        f"{sf['unanswered']}, unexpected answers {sf['unexpected']}, answered past their {r['frame_deadline_ms']} ms "
        f"deadline {sf['late']} (max {sf['max_late_ms'] or 0:.0f} ms past, as the client saw it)"
    )
    print(f"  INTERNAL answers: server {r['internal']['server']}, clients {r['internal']['clients']}")
    print(
        f"  fds start {r['fds']['start']} max {r['fds']['max']} after {r['fds']['after']}; "
        f"threads start {r['threads']['start']} max {r['threads']['max']} after {r['threads']['after']}; "
        f"gRPC's pool start {r['grpc_pool_threads']['start']} max {r['grpc_pool_threads']['max']} "
        f"after {r['grpc_pool_threads']['after']}"
    )
    if "tracemalloc" in r:
        print_memtrace(r["tracemalloc"])


def print_memtrace(t: dict[str, Any], top: int = 8) -> None:
    """The dumps of a traced soak: RSS beside traced Python memory and glibc's heap; the largest sites of the most
    traced dump and of the idle one after the load."""
    dumps = t["dumps"]
    if not dumps:
        return
    mib = 2.0**-20
    print(
        f"  tracemalloc ({dumps[0]['frames']} frames), MiB: RSS | traced now, peak since the previous dump | "
        "malloc in use, free in its arenas"
    )
    for d in dumps:
        m = d["malloc"] or {}
        heap = f"{m['in_use_bytes'] * mib:7.1f} {m['free_bytes'] * mib:7.1f}" if m else "    n/a"
        print(
            f"    {d['label']:>9s} at {d['t_s']:6.0f} s: {(d['rss_bytes'] or 0) * mib:7.1f} | "
            f"{d['traced_current_bytes'] * mib:7.1f} {d['traced_peak_bytes'] * mib:7.1f} | {heap}"
        )
    most = max(dumps, key=lambda d: d["traced_current_bytes"])
    for d in [most] + [d for d in dumps if d["label"] == "after" and d is not most]:
        print(f"  largest Python allocation sites at {d['label']} ({d['traced_current_bytes'] * mib:.1f} MiB traced):")
        for site in d["top_lines"][:top]:
            print(f"    {site['size_bytes'] * mib:8.2f} MiB {site['count']:7d} blocks  {site['site']}")


def print_overload(r: dict[str, Any]) -> None:
    load = r["load"]
    lat = load["latency_ms"] or {}
    print(
        f"capacity {r['capacity_rps']:.1f} req/s; open loop at {r['rate_rps']:.1f} req/s for {load['duration_s']:g} s"
    )
    print(f"  HTTP  sent {load['sent']}  answered {load['answered']}  by status {load['by_status']}")
    g = r["load_grpc"]
    glat = g["latency_ms"] or {}
    print(
        f"  gRPC  sent {g['sent']}  answered {g['answered']}  by status {g['by_status']}  "
        f"p99 {glat.get('p99', float('nan')):.1f} ms"
    )
    print(
        f"  HTTP admitted latency (client, from schedule) p50 {lat.get('p50', float('nan')):.1f} ms  "
        f"p99 {lat.get('p99', float('nan')):.1f} ms  max {lat.get('max', float('nan')):.1f} ms"
    )
    print(f"  HTTP admitted p99 as the server measured it (histogram bucket): <= {r['server_p99_s']} s")
    print(
        f"  unloaded p50 {r['baseline_p50_ms']:.1f} ms; back to normal {r['recovered_after_s']} s after the load "
        f"(probe p50s {r['recovery_p50_ms']})"
    )


def extra_env(pairs: list[str]) -> dict[str, str]:
    out = {}
    for p in pairs:
        name, sep, value = p.partition("=")
        if not sep or not name:
            raise SystemExit(f"--env wants NAME=VALUE, got {p!r}")
        out[name] = value
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mode", choices=("soak", "overload"))
    ap.add_argument("--model", type=Path, help="MODEL.onnx (default: the bundled model)")
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--load", type=float, default=None, help="fraction of capacity (soak 0.7, overload 2.0)")
    ap.add_argument("--sample-interval", type=float, default=5.0)
    ap.add_argument("--chaos-interval", type=float, default=2.0)
    ap.add_argument("--json", type=Path)
    ap.add_argument(
        "--env", action="append", default=[], metavar="NAME=VALUE", help="extra server environment (A/B runs)"
    )
    ap.add_argument(
        "--jemalloc",
        type=Path,
        default=None,
        metavar="PATH",
        help="run the server on jemalloc (LD_PRELOAD=PATH, MALLOC_CONF=background_thread:true), as the runtime "
        "image does (make soak passes it when libjemalloc.so.2 is installed); without it glibc's malloc with "
        "MALLOC_ARENA_MAX=2",
    )
    ap.add_argument(
        "--tracemalloc",
        type=int,
        default=0,
        metavar="N",
        help="soak: trace the server's Python allocations with N frames and dump the largest sites into the result "
        "(start, each window's end, the load's end, idle after it); slows the server",
    )
    ap.add_argument(
        "--tracemalloc-interval",
        type=float,
        default=None,
        metavar="S",
        help="seconds between the dumps during the load (default: the RSS window, 5 min or a third of the run)",
    )
    args = ap.parse_args(argv)
    if args.tracemalloc and args.mode != "soak":
        ap.error("--tracemalloc is for soak runs")
    if args.jemalloc is not None and not args.jemalloc.is_file():
        ap.error(f"--jemalloc {args.jemalloc}: no such file (Debian and Ubuntu: apt-get install libjemalloc2)")
    # The runtime image's allocator (docs/reliability.md, "Allocator"), or glibc's with two arenas (the A/B of
    # 2026-12-21 chose it over glibc's default; --env MALLOC_ARENA_MAX=8 measures that default on 2 cores).
    allocator = (
        {"LD_PRELOAD": str(args.jemalloc), "MALLOC_CONF": "background_thread:true"}
        if args.jemalloc is not None
        else {"MALLOC_ARENA_MAX": "2"}
    )
    env = {
        "GRASP_MAX_QUEUE": "32",
        "GRASP_REQUEST_TIMEOUT_MS": "2000",
        **allocator,
        **extra_env(args.env),
    }
    server = Server(args.model, env, tracemalloc_frames=args.tracemalloc)
    try:
        if args.mode == "soak":
            r = asyncio.run(
                soak(
                    server,
                    args.duration,
                    args.load or 0.7,
                    args.sample_interval,
                    args.chaos_interval,
                    memtrace_interval_s=args.tracemalloc_interval,
                )
            )
            print_soak(r)
        else:
            r = asyncio.run(overload(server, args.duration, args.load or 2.0, 2.0))
            print_overload(r)
    finally:
        rc = server.stop()
    print(f"server exit status {rc}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        meta = {
            **provenance(
                " ".join(["python", "-m", "bench.soak", *(argv if argv is not None else sys.argv[1:])]),
                f"{args.mode} run of grasp-serve with the bundled model on this machine",
            ),
            "server_env": env,
        }
        args.json.write_text(json.dumps({**meta, **r}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
