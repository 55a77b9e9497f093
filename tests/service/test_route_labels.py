"""Requests refused before routing are counted under the route they asked for, not ``unmatched``.

The in-flight body budget (503) and the declared-length check (413) answer in middleware, before the router
has put a route in the request's scope; their ``grasp_request_duration_seconds`` series must still say
``POST /v1/grasp`` (bench/soak.py and dashboards count a route's refusals there). A real server whose body
budget (32 KiB) is under the 64 KiB every body reserves refuses every body-carrying request before routing.
"""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families

from service.runtime import OnnxRuntime
from testsupport.service_harness import ServerThread, server_settings
from testsupport.tiny_model import make_model

BUDGET = 32 * 1024


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerThread]:
    model = make_model(tmp_path_factory.mktemp("model"), "multigrasp")
    settings = server_settings(max_body_bytes=BUDGET, max_inflight_body_bytes=BUDGET)
    with ServerThread(settings, OnnxRuntime(model, settings)) as srv:
        yield srv


def samples(http: str, name: str) -> list[tuple[dict[str, str], float]]:
    """``(labels, value)`` of every sample called ``name`` in the server's ``/metrics``."""
    text = httpx.get(http + "/metrics", timeout=10).text
    return [(s.labels, s.value) for f in text_string_to_metric_families(text) for s in f.samples if s.name == name]


def test_refusals_before_routing_carry_the_route_path(server: ServerThread) -> None:
    http = server.http_url
    with httpx.Client(base_url=http, timeout=10) as c:
        refused = [c.post("/v1/grasp", files={"rgb": ("rgb.png", b"x" * 1000)}) for _ in range(3)]
        too_large = c.post("/v1/grasp", content=b"x" * (BUDGET + 1), headers={"content-type": "image/png"})
        unknown = c.post("/no/such/route", content=b"x" * 100)
        wrong_method = c.put("/v1/grasp", content=b"x" * 100)
    assert [r.status_code for r in refused] == [503] * 3, [r.text for r in refused]
    assert too_large.status_code == 413 and unknown.status_code == 503 and wrong_method.status_code == 503
    # Refused by the body budget, not by the handler's own admission (which answers 503 too).
    rejected = {labels["reason"]: v for labels, v in samples(http, "grasp_rejected_requests_total")}
    assert rejected.get("body_budget") == 5 and rejected.get("too_large") == 1, rejected
    counts = {
        (labels["method"], labels["status"]): v
        for labels, v in samples(http, "grasp_request_duration_seconds_count")
        if labels["protocol"] == "http"
    }
    assert counts.get(("POST /v1/grasp", "503")) == 3, counts
    assert counts.get(("POST /v1/grasp", "413")) == 1, counts
    # A method the route does not take still names the route (as the router's own 405 would); a path no route
    # knows stays "unmatched".
    assert counts.get(("PUT /v1/grasp", "503")) == 1, counts
    assert counts.get(("POST unmatched", "503")) == 1, counts
    assert not any(m == "POST unmatched" and s != "503" for m, s in counts), counts
