"""The scale demo's run: replicas behind nginx, the load phases, the kill, and the checks."""

from __future__ import annotations

import re
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from scaledemo.load import LoadRun
from scaledemo.nginx import Nginx
from scaledemo.processes import DemoError, tool_path
from scaledemo.replica import Replica
from scaledemo.report import loadtest_summary


@dataclass
class Demo:
    model: Path | None
    replicas: int
    duration_s: float
    warmup_s: float
    concurrency: int
    kill_at: float
    workdir: Path
    kill_signal: signal.Signals
    nginx_exe: str
    ready_timeout_s: float = 120.0
    servers: list[Replica] = field(default_factory=list)
    nginx: Nginx | None = None
    loads: list[LoadRun] = field(default_factory=list)
    checks: list[dict[str, Any]] = field(default_factory=list)

    def check(self, name: str, ok: bool, detail: str) -> None:
        self.checks.append({"check": name, "ok": bool(ok), "detail": detail})

    def load(self, name: str, target: str, stream: bool = False, window_s: float | None = None) -> LoadRun:
        out = self.workdir / f"loadtest-{name}.json"
        duration = f"{window_s or self.duration_s:g}"
        cmd = [tool_path("grasp-loadtest"), "--target", target, "--concurrency", str(self.concurrency)]
        cmd += ["--duration", duration, "--warmup", f"{self.warmup_s:g}", "--json", str(out), "--quiet"]
        if stream:
            cmd.append("--stream")
        run = LoadRun(name, cmd, out, self.workdir / f"loadtest-{name}.log")
        self.loads.append(run)
        return run.start()

    @property
    def load_timeout_s(self) -> float:
        return 3 * self.duration_s + self.warmup_s + 60.0

    def snapshot(self) -> list[dict[str, int]]:
        return [r.answered() for r in self.servers]

    def run(self) -> dict[str, Any]:
        logs = self.workdir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        t_start = time.monotonic()
        self.servers = [Replica(f"replica-{i + 1}", self.model, logs) for i in range(self.replicas)]
        for r in self.servers:
            r.wait_ready(self.ready_timeout_s)
        self.nginx = Nginx(self.servers, self.workdir / "nginx", self.nginx_exe)
        self.nginx.start()
        startup_s = time.monotonic() - t_start
        http = f"http://127.0.0.1:{self.nginx.http_port}"
        grpc = f"grpc://127.0.0.1:{self.nginx.grpc_port}"

        phases: dict[str, Any] = {}
        for name, target, kind, stream in (
            ("http", http, "http", False),
            ("grpc", grpc, "grpc", False),
            ("grpc-stream", grpc, "stream", True),
        ):
            before = self.snapshot()
            result = self.load(name, target, stream).wait(self.load_timeout_s)
            after = self.snapshot()
            per_replica = [a[kind] - b[kind] for a, b in zip(after, before, strict=True)]
            phases[name] = {"loadtest": loadtest_summary(result), "answered_by_replica": per_replica}
            self.check(
                f"{name}: no errors through nginx",
                result["errors"] == 0 and result["answered"] > 0,
                f"answered {result['answered']}, errors {result['errors']} {result['by_status']}",
            )
            self.check(
                f"{name}: every replica answered",
                all(n > 0 for n in per_replica),
                "answered per replica (their /metrics): " + ", ".join(map(str, per_replica)),
            )
        phases["failover"] = self.failover(http, grpc)
        return {
            "startup_s": round(startup_s, 2),
            "nginx": {"http_port": self.nginx.http_port, "grpc_port": self.nginx.grpc_port, "pid": self.nginx.pid},
            "replicas": [
                {"name": r.name, "pid": r.pid, "http_port": r.http_port, "grpc_port": r.grpc_port} for r in self.servers
            ],
            "phases": phases,
        }

    def failover(self, http: str, grpc: str) -> dict[str, Any]:
        assert self.nginx is not None
        victim, survivor = self.servers[-1], self.servers[0]
        offset = self.nginx.log_offset()
        victim_start = victim.answered()
        # Three times the other phases' window: the two load tests start at different moments (a Python
        # start-up each, slow on a busy machine), and the kill must fall inside both.
        window_s = 3 * self.duration_s
        runs = [
            self.load("failover-http", http, window_s=window_s),
            self.load("failover-grpc", grpc, window_s=window_s),
        ]
        # Kill mid-test: once the victim is seen answering both protocols, plus kill_at of the window.
        deadline = time.monotonic() + self.load_timeout_s
        while True:
            now = victim.answered()
            if now["http"] > victim_start["http"] and now["grpc"] > victim_start["grpc"]:
                break
            if time.monotonic() > deadline or any(r.proc is not None and r.proc.poll() is not None for r in runs):
                raise DemoError(f"{victim.name} saw no load in the failover phase; see {self.workdir}")
            time.sleep(0.05)
        time.sleep(self.kill_at * window_s)
        survivor_before = survivor.answered()
        t0 = time.time()
        victim.proc.send_signal(self.kill_signal)
        victim.proc.wait()
        t1 = time.time()
        results = [run.wait(self.load_timeout_s) for run in runs]
        survivor_after = survivor.answered()

        entries = self.nginx.log_entries(offset)
        victim_addrs = {victim.http_addr, victim.grpc_addr}

        def upstreams(e: dict[str, Any]) -> list[str]:
            return [a.strip() for a in re.split(r"[,:]\s", str(e.get("upstream_addr", ""))) if a.strip()]

        def start(e: dict[str, Any]) -> float:
            return float(e["msec"]) - float(e["request_time"])

        detect = [e for e in entries if e.get("uri") != "/nginx-healthz"]
        to_victim = [e for e in detect if victim_addrs & set(upstreams(e))]
        in_flight = [e for e in to_victim if start(e) <= t1 and float(e["msec"]) >= t0]
        victim_before_kill = [e for e in to_victim if float(e["msec"]) < t0 and int(e["status"]) == 200]
        passed_on = [e for e in to_victim if len(upstreams(e)) > 1 and int(e["status"]) == 200]
        failed_after_kill = [e for e in detect if start(e) > t1 and int(e["status"]) >= 500]
        errors = sum(int(r["errors"]) for r in results)
        survivor_delta = {k: survivor_after[k] - survivor_before[k] for k in ("http", "grpc")}

        self.check(
            "failover: the killed replica was serving before the kill",
            len(victim_before_kill) > 0,
            f"{len(victim_before_kill)} requests answered by {victim.name} in this phase before the kill",
        )
        self.check(
            "failover: the survivor kept answering after the kill",
            all(v > 0 for v in survivor_delta.values()),
            f"{survivor.name} answered after the kill: http {survivor_delta['http']}, grpc {survivor_delta['grpc']}",
        )
        self.check(
            "failover: failed requests <= requests in flight on the killed replica",
            errors <= len(in_flight),
            f"load-test errors {errors} (http {results[0]['by_status']}, grpc {results[1]['by_status']}); "
            f"in flight on {victim.name} at the kill: {len(in_flight)}, of which nginx passed "
            f"{sum(1 for e in in_flight if e in passed_on)} on to another replica",
        )
        self.check(
            "failover: no request that started after the kill failed",
            not failed_after_kill,
            f"{len(failed_after_kill)} failed (nginx log)",
        )
        return {
            "killed": victim.name,
            "signal": self.kill_signal.name,
            "kill_window_s": round(t1 - t0, 4),
            "loadtest": {"http": loadtest_summary(results[0]), "grpc": loadtest_summary(results[1])},
            "errors": errors,
            "in_flight_on_killed": len(in_flight),
            "passed_on_by_nginx": len(passed_on),
            "failed_after_kill": len(failed_after_kill),
            "survivor_answered_after_kill": survivor_delta,
            "nginx_log_entries": len(detect),
        }

    def stop(self) -> None:
        for run in self.loads:
            run.stop()
        if self.nginx is not None:
            self.nginx.stop()
        for r in self.servers:
            r.stop()
