"""Opt-in tracemalloc dumps (service/memtrace.py): a real ``grasp-serve`` traced from start-up writes its largest
allocation sites at each SIGUSR1 and keeps serving; unset, nothing is traced."""

from __future__ import annotations

import re
import signal
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from pydantic import ValidationError

from service.memtrace import read_dumps, start
from service.settings import Settings
from testsupport.launcher import ServeProcess
from testsupport.service_harness import png, scene
from testsupport.tiny_model import make_model

FRAMES = 5
SITE = re.compile(r"^[^/].*:\d+$")  # "service/x.py:12", relative to its import root


def dumps_after(srv: ServeProcess, path: Path, n: int) -> list[dict[str, Any]]:
    """Send SIGUSR1 and return the dumps once there are ``n`` (the dump runs on a server thread, after the signal)."""
    srv.signal(signal.SIGUSR1)
    give_up = time.monotonic() + 60  # a guard against a hang, not a speed bound
    while len(dumps := read_dumps(path)) < n:
        assert time.monotonic() < give_up, f"no dump {n} in 60 s: {srv.tail()}"
        time.sleep(0.05)
    return dumps


def test_sigusr1_appends_the_largest_allocation_sites(tmp_path: Path) -> None:
    model = make_model(tmp_path, "multigrasp")
    out = tmp_path / "trace" / "dumps.jsonl"
    env = {"GRASP_TRACEMALLOC_FRAMES": str(FRAMES), "GRASP_TRACEMALLOC_FILE": str(out)}
    rgb, depth = scene(160, 120)
    files = {"rgb": ("rgb.png", png(rgb)), "depth": ("depth.png", png(depth))}
    with ServeProcess(model, env=env) as srv, httpx.Client(base_url=srv.http, timeout=30) as c:
        assert all(c.post("/v1/grasp", files=files).status_code == 200 for _ in range(3))
        dumps_after(srv, out, 1)
        assert c.post("/v1/grasp", files=files).status_code == 200  # still serving
        dumps = dumps_after(srv, out, 2)
    assert srv.returncode == 0, srv.tail()
    assert [d["seq"] for d in dumps] == [1, 2]
    for d in dumps:
        assert d["frames"] == FRAMES
        assert 0 < d["traced_current_bytes"] <= d["traced_peak_bytes"], d
        # Traced from after the imports: the server's own objects (app, pools, metrics), MBs, and far under its RSS
        # (module code, onnxruntime, native libraries).
        assert d["rss_bytes"] > 10 * d["traced_current_bytes"] > 10_000_000, d
        assert d["malloc"] is None or d["malloc"]["in_use_bytes"] > 0
        for kind in ("top_lines", "top_tracebacks"):
            sizes = [s["size_bytes"] for s in d[kind]]
            assert len(sizes) > 10 and sizes == sorted(sizes, reverse=True) and sizes[-1] > 0, d[kind]
            assert all(s["count"] > 0 for s in d[kind])
        assert all(SITE.match(s["site"]) for s in d["top_lines"]), d["top_lines"]
        assert all(0 < len(s["frames"]) <= FRAMES and all(map(SITE.match, s["frames"])) for s in d["top_tracebacks"])
    # Sites name the service's own code (its start-up and its requests hold memory), not only libraries.
    frames = {f for d in dumps for s in d["top_tracebacks"] for f in s["frames"]}
    assert any(f.startswith("service/") for f in frames), sorted(frames)


def test_off_by_default_and_a_file_is_required() -> None:
    assert Settings().tracemalloc_frames == 0
    assert start(Settings()) is None
    with pytest.raises(ValidationError, match="tracemalloc_file"):
        Settings(tracemalloc_frames=3)
