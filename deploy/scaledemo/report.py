"""The scale demo's printed table."""

from __future__ import annotations

import sys
from typing import Any, TextIO


def loadtest_summary(result: dict[str, Any]) -> dict[str, Any]:
    keys = ("transport", "concurrency", "sent", "answered", "errors", "by_status", "throughput_rps", "latency_ms")
    return {k: result.get(k) for k in keys}


def print_report(doc: dict[str, Any], out: TextIO = sys.stdout) -> None:
    print(
        f"nginx http=127.0.0.1:{doc['nginx']['http_port']} grpc=127.0.0.1:{doc['nginx']['grpc_port']}; replicas: "
        + ", ".join(f"{r['name']} http={r['http_port']} grpc={r['grpc_port']}" for r in doc["replicas"]),
        file=out,
    )
    print(
        f"\n{'phase':<14}{'sent':>7}{'answered':>10}{'errors':>8}{'req/s':>9}{'p50 ms':>9}{'p99 ms':>9}"
        "   answered per replica (their /metrics, warm-up included)",
        file=out,
    )
    for name, phase in doc["phases"].items():
        rows = phase["loadtest"].items() if name == "failover" else [("", phase["loadtest"])]
        for sub, lt in rows:
            lat = lt.get("latency_ms") or {}
            label = f"{name}-{sub}" if sub else name
            spread = ", ".join(map(str, phase.get("answered_by_replica", []))) or "-"
            print(
                f"{label:<14}{lt['sent']:>7}{lt['answered']:>10}{lt['errors']:>8}{lt['throughput_rps']:>9.1f}"
                f"{lat.get('p50', float('nan')):>9.1f}{lat.get('p99', float('nan')):>9.1f}   {spread}",
                file=out,
            )
    f = doc["phases"]["failover"]
    print(
        f"\nfailover: killed {f['killed']} ({f['signal']}); errors {f['errors']}, in flight on it "
        f"{f['in_flight_on_killed']}, passed on by nginx {f['passed_on_by_nginx']}, failed after the kill "
        f"{f['failed_after_kill']}; survivor answered after the kill {f['survivor_answered_after_kill']}",
        file=out,
    )
    print("", file=out)
    for c in doc["checks"]:
        print(f"[{'ok' if c['ok'] else 'FAIL'}] {c['check']}: {c['detail']}", file=out)
