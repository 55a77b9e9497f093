"""Open-loop overload at 1.5x the measured capacity, 30 s, against a real ``grasp-serve`` (bench/soak.py).

1.5x, not 2x: the load generator shares the 2 cores with the server, and at 2x on a quiet machine
(2026-12-21: capacity 54 req/s, HTTP at 108 req/s plus gRPC at 27) it could not send its own schedule
(943 arrivals past its in-flight cap), so the run measured the generator; at 1.5x (78 + 19 req/s) it sent
every arrival on time and the server still refused about 45 % of them: overloaded for real.

Every request gets an answer: 200, or a refusal (HTTP 503 / gRPC ``RESOURCE_EXHAUSTED``), or a
deadline answer (504 / ``DEADLINE_EXCEEDED``), or, for a request whose client gave up mid-body, the
server's 499; none is lost. Asserted on what the server did (its own counters and histograms from
``/metrics``), not on the load generator's view, which on 2 shared cores includes its own lag; a
generator that overflows its in-flight cap is reported as a fault of the harness (the load test's
timeout bounds each whole request, so its in-flight count stays under ``rate x timeout``). The
latency of the admitted ones is bounded by the settings (the request deadline), not by the length of
the overload, and once the load stops the unloaded latency is back within a few seconds. Bounds come
from the settings, never from absolute speed: the CPU is shared.
"""

from __future__ import annotations

import asyncio
import importlib.util
import json
import os
import sys
from pathlib import Path
from types import ModuleType

REPO = Path(__file__).resolve().parents[2]
DURATION_S = float(os.environ.get("OVERLOAD_DURATION_S", "30"))
DEADLINE_S = 2.0
MAX_QUEUE = 16
FACTOR = float(os.environ.get("OVERLOAD_FACTOR", "1.5"))


def load_soak() -> ModuleType:
    if "soak_bench" in sys.modules:
        return sys.modules["soak_bench"]
    spec = importlib.util.spec_from_file_location("soak_bench", REPO / "bench" / "soak.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["soak_bench"] = module
    spec.loader.exec_module(module)
    return module


def test_over_capacity_every_request_answered_and_latency_bounded(tmp_path: Path) -> None:
    soak = load_soak()
    env = {"GRASP_MAX_QUEUE": str(MAX_QUEUE), "GRASP_REQUEST_TIMEOUT_MS": str(int(DEADLINE_S * 1000))}
    server = soak.Server(None, env)  # the bundled default model: a realistic cost per request
    try:
        r = asyncio.run(soak.overload(server, DURATION_S, FACTOR, DEADLINE_S))
        soak.print_overload(r)
        (tmp_path / "overload.json").write_text(json.dumps(r, indent=2))
    finally:
        assert server.stop() == 0
    http, grpc_ = r["load"], r["load_grpc"]
    # The harness first: a load generator that fell behind on the shared cores (client_overflow: more requests in
    # flight than its cap) measured itself, not the server. The cap is sized so that this cannot happen while the
    # server answers within its deadline (bench/soak.py max_inflight).
    overflow = {k: d["by_status"].get("client_overflow", 0) for k, d in (("http", http), ("grpc", grpc_))}
    assert not any(overflow.values()), f"test harness: the load generator overflowed ({overflow}), not a server fault"
    # What the server did, from its own counters (/metrics): every request it finished was answered 200, refused
    # (503 / RESOURCE_EXHAUSTED) or answered at its deadline (504 / DEADLINE_EXCEEDED); never a 500 or INTERNAL.
    served = r["server_counts"]
    # A POST refused before routing (the in-flight body budget answers 503 before the app sees it) is counted
    # under its route too (service.http_app.route_path), so "POST /v1/grasp" holds every answer to the generator.
    by_http, by_grpc = served.get("http POST /v1/grasp", {}), served.get("grpc Detect", {})
    assert "http POST unmatched" not in served, served
    # 499: the generator's whole-request timeout (deadline + 3 s) ran out while the server was still reading the
    # body, when the two share starved cores (a fresh clone on 2026-12-22 saw 3). Each one is one of the
    # generator's own timeouts, so they are bounded by those, and they are still answers the server finished.
    assert set(by_http) <= {"200", "499", "503", "504"}, served
    assert by_http.get("499", 0) <= http["by_status"].get("timeout", 0), (served, http["by_status"])
    assert set(by_grpc) <= {"OK", "RESOURCE_EXHAUSTED", "DEADLINE_EXCEEDED"}, served
    # Overloaded for real (otherwise the test proves nothing), and still serving.
    assert by_http.get("503", 0) + by_grpc.get("RESOURCE_EXHAUSTED", 0) > 0, served
    assert by_http.get("200", 0) > 0 and by_grpc.get("OK", 0) > 0, served
    # None lost: the server answered every request the generator sent (a request admitted but never answered
    # would be missing here; refusals before the body is read are counted by the server too).
    # A lost request is one the server never finished: its count would fall short of what was sent. The server's
    # count can run a little over (a fresh clone on 2026-12-21 counted 20 more answers than the generator's 1594,
    # with the counters read without the settling pauses bench/soak.py now takes), so it is bounded, not equal.
    for counted, load in ((sum(by_http.values()), http), (sum(by_grpc.values()), grpc_)):
        assert load["sent"] <= counted <= load["sent"] + max(16, load["sent"] // 50), (served, load["by_status"])
    # The server's own view of admitted latency: the deadline bounds it. A request that passed its last
    # deadline check still decodes and joins one batch, so allow one histogram bucket past the deadline's own
    # (2.5 s -> 5 s) for a starved CPU; a queue growing with the overload would reach the 30 s of the run.
    assert r["server_p99_s"] <= 2 * DEADLINE_S + 1.0, r["server_p99_s"]
    # The client's view (from each request's scheduled time) adds the load generator's own lag on a shared CPU:
    # it is printed, not bounded. Once the load stops the server is back to its unloaded latency.
    assert r["recovered_after_s"] is not None and r["recovered_after_s"] < 5.0, r["recovery_p50_ms"]
    assert "Traceback" not in "".join(server.stderr)
