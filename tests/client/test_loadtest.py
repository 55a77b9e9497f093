"""grasp-loadtest against real servers: the real grasp-serve (tiny model) and a deliberately slow fake."""

from __future__ import annotations

import importlib.util
import json
import time
from pathlib import Path

import pytest

from grasp_client.loadstats import Recorder, latency_summary, summarize
from grasp_client.loadtest import get_args_parser, main, with_sequence
from service.grpc_gen.grasp.v1 import grasp_pb2 as pb
from tests.client.servers import (
    FakeBehaviour,
    FakeHttpServer,
    ServerHandle,
)
from testsupport.ci import skip_or_fail

KEYS = {
    "target",
    "mode",
    "concurrency",
    "rate",
    "duration_s",
    "sent",
    "answered",
    "errors",
    "by_status",
    "throughput_rps",
    "latency_ms",
}
LATENCY_KEYS = ["p50", "p90", "p99", "p99.9", "max"]


def run_cli(tmp_path: Path, *argv: str) -> dict:  # type: ignore[type-arg]
    out = tmp_path / f"lt-{time.monotonic_ns()}.json"
    args = get_args_parser().parse_args([*argv, "--json", str(out), "--quiet"])
    main(args)
    doc: dict = json.loads(out.read_text())  # type: ignore[type-arg]
    return doc


def _wait_count(fn, want: float, timeout_s: float = 5.0) -> float:  # type: ignore[no-untyped-def]
    # The server counts a request when it has finished it, a moment after the client has its answer.
    deadline = time.monotonic() + timeout_s
    while (got := fn()) < want and time.monotonic() < deadline:
        time.sleep(0.05)
    return float(got)


def _check_doc(doc: dict, mode: str) -> None:  # type: ignore[type-arg]
    assert doc.keys() >= KEYS
    assert doc["mode"] == mode
    assert doc["sent"] == doc["answered"] + doc["errors"]
    assert sum(doc["by_status"].values()) == doc["sent"]
    assert doc["answered"] > 0 and doc["throughput_rps"] > 0
    lat = [doc["latency_ms"][k] for k in LATENCY_KEYS]
    assert lat == sorted(lat) and lat[0] > 0


@pytest.mark.parametrize(
    ("transport", "extra"), [("http", []), ("grpc", []), ("grpc-stream", ["--stream"])], ids=["http", "grpc", "stream"]
)
def test_closed_loop_counts_every_request(
    server: ServerHandle,
    tmp_path: Path,
    transport: str,
    extra: list[str],
) -> None:
    target = server.http if transport == "http" else server.grpc
    method = {"http": "POST /v1/grasp", "grpc": "Detect", "grpc-stream": "StreamDetect.frame"}[transport]

    def count() -> float:
        return server.http_count(method) if transport == "http" else server.grpc_count(method)

    before = count()
    doc = run_cli(tmp_path, "--target", target, *extra, "--concurrency", "2", "--duration", "1.5", "--warmup", "0.3")
    _check_doc(doc, "closed")
    assert doc["transport"] == transport
    assert doc["errors"] == 0 and doc["by_status"] == {"200" if transport == "http" else "OK": doc["sent"]}
    # Nothing lost, nothing invented: the server finished exactly what the tool sent (warm-up included).
    total = doc["sent"] + doc["warmup_sent"]
    assert _wait_count(count, before + total) == before + total


def test_open_loop_against_real_server_with_real_data(
    server: ServerHandle,
    tmp_path: Path,
    cornell_root: Path,
) -> None:
    doc = run_cli(
        tmp_path,
        *("--target", server.http, "--concurrency", "2", "--duration", "2", "--rate", "15", "--warmup", "0.3"),
        *("--data", str(cornell_root), "--max-payloads", "4"),
    )
    _check_doc(doc, "open")
    assert doc["rate"] == 15 and doc["payloads"] == 4 and "real frames" in doc["payload"]
    # The schedule, not the server, sets the send rate: 2 s at 15/s.
    assert 27 <= doc["sent"] <= 31


@pytest.mark.parametrize("stream", [False, True], ids=["grpc", "stream"])
def test_open_loop_grpc_counts_every_request(server: ServerHandle, tmp_path: Path, stream: bool) -> None:
    method = "StreamDetect.frame" if stream else "Detect"
    before = server.grpc_count(method)
    argv = ["--target", server.grpc, "--concurrency", "2", "--duration", "1.5", "--rate", "20", "--warmup", "0"]
    doc = run_cli(tmp_path, *argv, *(["--stream"] if stream else []))
    _check_doc(doc, "open")
    assert doc["sent"] == 30 and doc["by_status"] == {"OK": 30}
    assert _wait_count(lambda: server.grpc_count(method), before + 30) == before + 30


@pytest.mark.parametrize("rate", [[], ["--rate", "20"]], ids=["closed", "open"])
def test_stream_frame_errors_are_counted_by_code_and_the_streams_go_on(
    server: ServerHandle,
    tmp_path: Path,
    rate: list[str],
) -> None:
    # A 1 ms deadline per frame: the server answers (nearly) every frame DEADLINE_EXCEEDED in its own slot.
    before = server.count("grpc", "StreamDetect.frame", "DEADLINE_EXCEEDED")
    argv = ["--target", server.grpc, "--stream", "--concurrency", "2", "--duration", "1", "--warmup", "0"]
    doc = run_cli(tmp_path, *argv, *rate, "--deadline-ms", "1")
    late = doc["by_status"].get("DEADLINE_EXCEEDED", 0)
    assert set(doc["by_status"]) <= {"OK", "DEADLINE_EXCEEDED"}, doc["by_status"]
    assert late > 0 and doc["errors"] == late and doc["sent"] == doc["answered"] + late
    frames = doc["stream_frames"]
    # The streams never broke: every frame was answered exactly once, on the streams it was sent on.
    assert frames["sent"] == frames["answered_once"] == doc["sent"]
    assert frames["unanswered"] == frames["unexpected"] == 0 and isinstance(frames["late"], int)
    got = _wait_count(lambda: server.count("grpc", "StreamDetect.frame", "DEADLINE_EXCEEDED"), before + late)
    assert got >= before + late
    assert server.count("grpc", "StreamDetect", "INTERNAL") == 0


def test_open_loop_on_a_slow_server_shows_overload_not_a_slower_client(tmp_path: Path) -> None:
    # 10 requests/s of capacity (one at a time, 0.1 s each), a short queue, then 503s.
    slow = FakeBehaviour(delay_s=0.1, capacity=1, max_waiting=4)
    with FakeHttpServer(slow) as srv:
        common = ("--target", srv.url, "--concurrency", "1", "--duration", "2", "--warmup", "0", "--timeout", "1")
        closed = run_cli(tmp_path, *common)
        opened = run_cli(tmp_path, *common, "--rate", "40")
    # Closed loop slows down to the server's pace ...
    assert closed["sent"] <= 25 and closed["errors"] == 0
    # ... open loop keeps sending on schedule, and the overload shows as rejections and latency.
    assert 76 <= opened["sent"] <= 82 and opened["send_rate_rps"] >= 38
    assert opened["sent"] == opened["answered"] + opened["errors"]
    assert opened["by_status"].get("503", 0) > 20
    assert opened["answered"] <= 30
    assert opened["latency_ms"]["p90"] > 3 * closed["latency_ms"]["p50"]


def test_timeout_bounds_the_whole_request_not_each_read(tmp_path: Path) -> None:
    # Each chunk of the answer comes 0.3 s after the last: no single read waits past --timeout 0.5, but the
    # whole answer takes about 1.8 s. httpx's own timeout is per read; the load test's is per request.
    trickling = FakeBehaviour(trickle_s=0.3)
    with FakeHttpServer(trickling) as srv:
        doc = run_cli(
            tmp_path,
            "--target",
            srv.url,
            "--concurrency",
            "2",
            "--duration",
            "1.5",
            "--warmup",
            "0",
            "--timeout",
            "0.5",
        )
    assert doc["sent"] > 0 and doc["by_status"] == {"timeout": doc["sent"]}, doc["by_status"]


def test_sweep_writes_levels_and_png(server: ServerHandle, tmp_path: Path) -> None:
    if importlib.util.find_spec("matplotlib") is None:
        skip_or_fail("matplotlib is not installed (the train extra): the sweep's plot needs it")
    out = tmp_path / "sweep.json"
    argv = ["--target", server.grpc, "--duration", "0.7", "--warmup", "0.2", "--sweep", "1,3"]
    args = get_args_parser().parse_args([*argv, "--json", str(out), "--quiet"])
    assert main(args) == 0
    doc = json.loads(out.read_text())
    assert doc["sweep"] == "concurrency" and [r["concurrency"] for r in doc["levels"]] == [1, 3]
    for r in doc["levels"]:
        _check_doc(r, "closed")
    png = Path(doc["plot"])
    assert png == out.with_suffix(".png") and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_wrong_choices_are_listed(capsys: pytest.CaptureFixture[str]) -> None:
    p = get_args_parser()
    with pytest.raises(SystemExit):
        p.parse_args(["--target", "ftp://127.0.0.1:1"])
    assert "http://, grpc://" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        p.parse_args(["--target", "grpc://127.0.0.1:1", "--encoding", "jpeg2000"])
    assert "'raw', 'encoded'" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="--stream needs a grpc:// target"):
        main(p.parse_args(["--target", "http://127.0.0.1:1", "--stream"]))


def test_unreachable_target_counts_errors(tmp_path: Path) -> None:
    from tests.client.servers import free_port

    doc = run_cli(tmp_path, "--target", f"http://127.0.0.1:{free_port()}", "--duration", "0.3", "--warmup", "0")
    assert doc["answered"] == 0 and doc["sent"] == doc["errors"] > 0
    assert set(doc["by_status"]) == {"connect_error"} and doc["latency_ms"] is None


def test_percentiles_come_from_the_recorded_latencies() -> None:
    # 1..1000 ms: the percentiles are the samples themselves, and the mean is not the median.
    lat = latency_summary([i / 1000 for i in range(1, 1001)] + [10.0])
    assert lat is not None
    assert lat["p50"] == pytest.approx(501.0) and lat["p99"] == pytest.approx(991.0)
    assert lat["max"] == pytest.approx(10000.0) and lat["mean"] > lat["p50"]
    rec = Recorder()
    for s in ["200"] * 3 + ["503", "timeout"]:
        rec.record(s, 0.01, 1.0)
    doc = summarize(rec, window_start=0.0, duration_s=1.0, target="t", mode="closed")
    assert (doc["sent"], doc["answered"], doc["errors"]) == (5, 3, 2)
    assert doc["by_status"] == {"200": 3, "503": 1, "timeout": 1}


def test_sequence_appended_to_a_serialized_request() -> None:
    req = pb.DetectRequest(top_k=3, sequence=1, frame_id="f")
    out = pb.DetectRequest.FromString(with_sequence(req.SerializeToString(), 300_000))
    assert out.sequence == 300_000 and out.top_k == 3 and out.frame_id == "f"
