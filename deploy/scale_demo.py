"""``make scale-demo``: the docker-compose topology without Docker, on this machine, all on 127.0.0.1.

    python deploy/scale_demo.py [--model MODEL.onnx] [--replicas 2] [--duration 5] [--concurrency 4] [--json OUT]

What it runs (every process on free 127.0.0.1 ports, all stopped at the end):

* ``--replicas`` ``grasp-serve`` processes (port 0: each picks free ports and says which);
* Debian's nginx as the current user (``daemon off``, its own prefix, logs and temp dirs in a temp folder)
  with ``deploy/nginx/grasp.conf.template``: the same file docker-compose mounts into the nginx image,
  rendered with the same ``envsubst``;
* ``grasp-loadtest`` through nginx, one phase each: HTTP, gRPC unary, gRPC ``StreamDetect``;
* then HTTP and gRPC load together (3 x ``--duration``) while one replica is killed (``--signal``,
  default SIGKILL) a third of the way in.

What it proves, from each replica's own ``/metrics`` and nginx's access log (JSON lines):

* every replica answered HTTP, gRPC and stream requests in every phase (the balancer spreads load);
* after the kill the survivor keeps answering, the failed requests (as the load test counted them) are
  at most the requests that were in flight on the killed replica (nginx's log: sent to it, started
  before it died, finished after), and no request that started after the kill failed.

Prints a table and exits 0 when every check holds, 1 otherwise; ``--json OUT`` writes every number.
"""

from __future__ import annotations

import argparse
import contextlib
import grp
import json
import os
import pwd
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from prometheus_client.parser import text_string_to_metric_families

HERE = Path(__file__).resolve().parent
TEMPLATE = HERE / "nginx" / "grasp.conf.template"
#: Passive health check of every upstream server (open-source nginx has no active ones). docker-compose.yml
#: writes the same parameters into GRASP_HTTP_SERVERS / GRASP_GRPC_SERVERS (a test keeps them equal).
UPSTREAM_PARAMS = "max_fails=1 fail_timeout=10s"
#: The template's placeholders: exactly these are rendered, nginx's own ``$variables`` are left alone.
PLACEHOLDERS = (
    "NGINX_HTTP_LISTEN",
    "NGINX_GRPC_LISTEN",
    "GRASP_HTTP_SERVERS",
    "GRASP_GRPC_SERVERS",
    "NGINX_ACCESS_LOG",
)

READY_LINE = re.compile(r"ready to accept: http=(?P<http_host>\S+):(?P<http>\d+) grpc=(?P<grpc_host>\S+):(?P<grpc>\d+)")
#: ``grasp_request_duration_seconds`` ``method`` labels of detection requests, by what they count for.
DETECT_METHODS = {"http": ("POST /v1/grasp",), "grpc": ("Detect",), "stream": ("StreamDetect.frame",)}
OK = {"http": "200", "grpc": "OK", "stream": "OK"}


class DemoError(RuntimeError):
    """Something the demo needs did not work; the message says what."""


# ---- the nginx configuration -------------------------------------------------------------------


def upstream_servers(addresses: list[str]) -> str:
    """The value of GRASP_HTTP_SERVERS / GRASP_GRPC_SERVERS: one ``server`` line per replica."""
    return " ".join(f"server {a} {UPSTREAM_PARAMS};" for a in addresses)


def render_template(values: dict[str, str], template: Path = TEMPLATE, envsubst: str = "envsubst") -> str:
    """Render the template as the nginx image does: ``envsubst`` over the given variables only."""
    if set(values) != set(PLACEHOLDERS):
        raise ValueError(f"need exactly {PLACEHOLDERS}, got {sorted(values)}")
    exe = shutil.which(envsubst)
    if exe is None:
        raise DemoError("envsubst not found (Debian: apt-get install gettext-base; scripts/ci-deps.sh does)")
    shell_format = " ".join(f"${{{name}}}" for name in PLACEHOLDERS)
    out = subprocess.run(
        [exe, shell_format],
        input=template.read_text(),
        capture_output=True,
        text=True,
        check=True,
        env={"PATH": os.environ.get("PATH", ""), **values},
    ).stdout
    left = re.findall(r"\$\{?[A-Z][A-Z0-9_]*\}?", out)
    if left:
        raise DemoError(f"placeholders left unrendered in {template}: {sorted(set(left))}")
    return out


def main_conf(prefix: Path, include: Path) -> str:
    """nginx.conf for a foreground nginx of the current user: everything it writes stays under ``prefix``."""
    lines = []
    if os.geteuid() == 0:
        # As root the workers would otherwise drop to "nobody", who cannot read the temp folder.
        lines.append(f"user {pwd.getpwuid(os.geteuid()).pw_name} {grp.getgrgid(os.getegid()).gr_name};")
    tmp = prefix / "tmp"
    lines += [
        "daemon off;",
        "worker_processes 1;",
        f"pid {prefix / 'nginx.pid'};",
        f"error_log {prefix / 'logs' / 'error.log'} notice;",
        "events { worker_connections 1024; }",
        "http {",
        "    default_type application/octet-stream;",
        f"    client_body_temp_path {tmp / 'client_body'};",
        f"    proxy_temp_path {tmp / 'proxy'};",
        f"    fastcgi_temp_path {tmp / 'fastcgi'};",
        f"    uwsgi_temp_path {tmp / 'uwsgi'};",
        f"    scgi_temp_path {tmp / 'scgi'};",
        f"    include {include};",
        "}",
    ]
    return "\n".join(lines) + "\n"


def find_nginx(explicit: str | None = None) -> str:
    for candidate in (explicit, shutil.which("nginx"), "/usr/sbin/nginx"):
        if candidate and os.access(candidate, os.X_OK):
            return candidate
    raise DemoError("nginx not found (Debian: apt-get install nginx; scripts/ci-deps.sh does)")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ---- processes ----------------------------------------------------------------------------------


def _tool(name: str) -> str:
    """A console script of this project: beside this interpreter first (the venv), then on PATH."""
    beside = Path(sys.executable).parent / name
    if beside.is_file() and os.access(beside, os.X_OK):
        return str(beside)
    found = shutil.which(name)
    if found is None:
        raise DemoError(f"{name} not found: install the project (pip install -e .) or run from its .venv")
    return found


def _stop(proc: subprocess.Popen[Any], grace_s: float) -> None:
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _get(url: str, timeout: float = 2.0) -> tuple[int, str]:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return int(r.status), r.read().decode()
    except urllib.error.HTTPError as exc:
        return int(exc.code), ""


class Replica:
    def __init__(self, name: str, model: Path | None, logs: Path) -> None:
        self.name = name
        self.log_path = logs / f"{name}.log"
        self.http_port = 0
        self.grpc_port = 0
        self._ready_line = threading.Event()
        cmd = [_tool("grasp-serve"), "--host", "127.0.0.1", "--http-port", "0", "--grpc-port", "0"]
        if model is not None:
            cmd += ["--model", str(model)]
        env = {
            **os.environ,
            # Several replicas share this machine's cores: one inference thread each.
            "GRASP_INTRA_OP_THREADS": "1",
            "GRASP_PREPROCESS_WORKERS": "1",
            "GRASP_SHUTDOWN_GRACE_S": "2",
            "GRASP_LOG_LEVEL": "warning",
        }
        self._log: TextIO = self.log_path.open("w")
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=self._log, stdin=subprocess.DEVNULL, text=True, env=env
        )
        self._reader = threading.Thread(target=self._read_stdout, name=f"{name}-stdout", daemon=True)
        self._reader.start()

    def _read_stdout(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            m = READY_LINE.search(line)
            if m and not self._ready_line.is_set():
                self.http_port, self.grpc_port = int(m["http"]), int(m["grpc"])
                self._ready_line.set()

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def http_addr(self) -> str:
        return f"127.0.0.1:{self.http_port}"

    @property
    def grpc_addr(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    def wait_ready(self, timeout_s: float) -> None:
        """Until the ports are known and ``/readyz`` answers 200 (model loaded and warmed)."""
        deadline = time.monotonic() + timeout_s
        while not self._ready_line.wait(0.05):
            self._check_alive()
            if time.monotonic() > deadline:
                raise DemoError(f"{self.name} did not start in {timeout_s:g} s; see {self.log_path}")
        while True:
            self._check_alive()
            with contextlib.suppress(OSError):
                if _get(f"http://{self.http_addr}/readyz")[0] == 200:
                    return
            if time.monotonic() > deadline:
                raise DemoError(f"{self.name} was not ready in {timeout_s:g} s; see {self.log_path}")
            time.sleep(0.05)

    def _check_alive(self) -> None:
        if self.proc.poll() is not None:
            self._log.flush()
            tail = self.log_path.read_text()[-2000:]
            raise DemoError(f"{self.name} exited with status {self.proc.returncode}:\n{tail}")

    def answered(self) -> dict[str, int]:
        """Detection requests this replica answered, by kind (http, grpc, stream), from its ``/metrics``."""
        status, text = _get(f"http://{self.http_addr}/metrics")
        if status != 200:
            raise DemoError(f"{self.name} /metrics answered {status}")
        return answered_from_metrics(text)

    def stop(self) -> None:
        _stop(self.proc, grace_s=10)
        self._reader.join(2)
        self._log.close()


def answered_from_metrics(text: str) -> dict[str, int]:
    counts = dict.fromkeys(DETECT_METHODS, 0)
    for family in text_string_to_metric_families(text):
        if family.name != "grasp_request_duration_seconds":
            continue
        for sample in family.samples:
            if not sample.name.endswith("_count"):
                continue
            for kind, methods in DETECT_METHODS.items():
                if (
                    sample.labels.get("protocol") == ("http" if kind == "http" else "grpc")
                    and sample.labels.get("method") in methods
                    and sample.labels.get("status") == OK[kind]
                ):
                    counts[kind] += int(sample.value)
    return counts


class Nginx:
    def __init__(self, replicas: list[Replica], prefix: Path, nginx: str) -> None:
        self.prefix = prefix
        for sub in ("logs", "tmp", "conf.d"):
            (prefix / sub).mkdir(parents=True, exist_ok=True)
        self.access_log = prefix / "logs" / "access.log"
        self.error_log = prefix / "logs" / "error.log"
        self.exe = nginx
        self.http_port = self.grpc_port = 0
        self.proc: subprocess.Popen[bytes] | None = None
        self.replicas = replicas

    def _write_conf(self) -> Path:
        self.http_port, self.grpc_port = free_port(), free_port()
        while self.grpc_port == self.http_port:
            self.grpc_port = free_port()
        values = {
            "NGINX_HTTP_LISTEN": f"127.0.0.1:{self.http_port}",
            "NGINX_GRPC_LISTEN": f"127.0.0.1:{self.grpc_port}",
            "GRASP_HTTP_SERVERS": upstream_servers([r.http_addr for r in self.replicas]),
            "GRASP_GRPC_SERVERS": upstream_servers([r.grpc_addr for r in self.replicas]),
            "NGINX_ACCESS_LOG": str(self.access_log),
        }
        include = self.prefix / "conf.d" / "grasp.conf"
        include.write_text(render_template(values))
        conf = self.prefix / "nginx.conf"
        conf.write_text(main_conf(self.prefix, include))
        return conf

    def _args(self, conf: Path) -> list[str]:
        return [self.exe, "-p", str(self.prefix), "-c", str(conf), "-e", str(self.error_log)]

    def start(self, timeout_s: float = 10.0, attempts: int = 3) -> None:
        for attempt in range(attempts):
            conf = self._write_conf()
            test = subprocess.run([*self._args(conf), "-t", "-q"], capture_output=True, text=True)
            if test.returncode != 0:
                raise DemoError(f"nginx -t rejected the configuration:\n{test.stderr}")
            self.proc = subprocess.Popen(self._args(conf), stdin=subprocess.DEVNULL)
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    break
                if all(_port_open(p) for p in (self.http_port, self.grpc_port)):
                    return
                time.sleep(0.05)
            log = self.error_log.read_text() if self.error_log.exists() else ""
            self.stop()
            # A free port taken by someone else between picking and binding: pick again.
            if "Address already in use" not in log or attempt == attempts - 1:
                raise DemoError(f"nginx did not start:\n{log[-2000:]}")

    @property
    def pid(self) -> int:
        return self.proc.pid if self.proc else 0

    def log_offset(self) -> int:
        return self.access_log.stat().st_size if self.access_log.exists() else 0

    def log_entries(self, offset: int) -> list[dict[str, Any]]:
        with self.access_log.open("rb") as f:
            f.seek(offset)
            return [json.loads(line) for line in f.read().decode().splitlines() if line.strip()]

    def stop(self) -> None:
        if self.proc is not None:
            _stop(self.proc, grace_s=5)


def _port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


@dataclass
class LoadRun:
    name: str
    cmd: list[str]
    out: Path
    log: Path
    proc: subprocess.Popen[bytes] | None = None
    _log: Any = None

    def start(self) -> LoadRun:
        self._log = self.log.open("wb")
        self.proc = subprocess.Popen(self.cmd, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        return self

    def wait(self, timeout_s: float) -> dict[str, Any]:
        assert self.proc is not None
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            _stop(self.proc, grace_s=2)
            raise DemoError(f"grasp-loadtest ({self.name}) ran past {timeout_s:g} s; see {self.log}") from None
        finally:
            self._log.close()
        if not self.out.exists():
            raise DemoError(
                f"grasp-loadtest ({self.name}) wrote no result (status {self.proc.returncode}):\n"
                + self.log.read_text()[-2000:]
            )
        result: dict[str, Any] = json.loads(self.out.read_text())
        return result

    def stop(self) -> None:
        if self.proc is not None:
            _stop(self.proc, grace_s=2)
        if self._log is not None and not self._log.closed:
            self._log.close()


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
        cmd = [_tool("grasp-loadtest"), "--target", target, "--concurrency", str(self.concurrency)]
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
            phases[name] = {"loadtest": _summary(result), "answered_by_replica": per_replica}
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
            "loadtest": {"http": _summary(results[0]), "grpc": _summary(results[1])},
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


def _summary(result: dict[str, Any]) -> dict[str, Any]:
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


@contextlib.contextmanager
def _signals_raise() -> Iterator[None]:
    """SIGTERM ends the demo like Ctrl-C does, so that every process it started is stopped."""

    def handler(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--model", type=Path, default=None, help="MODEL.onnx for the replicas (default: the bundled one)")
    ap.add_argument("--replicas", type=int, default=2, help="grasp-serve processes behind nginx (at least 2)")
    ap.add_argument("--duration", type=float, default=5.0, help="measured seconds of each load phase")
    ap.add_argument("--warmup", type=float, default=1.0, help="load-test warm-up per phase, not counted")
    ap.add_argument("--concurrency", type=int, default=4, help="load-test workers (or streams) per phase")
    ap.add_argument(
        "--kill-at", type=float, default=1 / 3, help="fraction of the failover window (3 x --duration) before the kill"
    )
    ap.add_argument(
        "--signal",
        choices=("KILL", "TERM"),
        default="KILL",
        help="how the replica dies: KILL (abrupt: the worst case) or TERM (graceful drain)",
    )
    ap.add_argument("--nginx", default=None, help="nginx binary (default: nginx on PATH, then /usr/sbin/nginx)")
    ap.add_argument("--json", type=Path, default=None, metavar="OUT", help="write every number as JSON")
    ap.add_argument("--keep", type=Path, default=None, metavar="DIR", help="keep configs and logs in DIR")
    args = ap.parse_args(argv)
    if args.replicas < 2:
        ap.error("--replicas must be at least 2 (one is killed)")
    if not 0 < args.kill_at < 1:
        ap.error("--kill-at must be between 0 and 1")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        nginx = find_nginx(args.nginx)
    except DemoError as exc:
        print(f"scale-demo: {exc}", file=sys.stderr)
        return 2
    with contextlib.ExitStack() as stack:
        if args.keep is not None:
            args.keep.mkdir(parents=True, exist_ok=True)
            workdir = args.keep.resolve()
        else:
            workdir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="grasp-scale-demo-")))
        demo = Demo(
            model=args.model.resolve() if args.model else None,
            replicas=args.replicas,
            duration_s=args.duration,
            warmup_s=args.warmup,
            concurrency=args.concurrency,
            kill_at=args.kill_at,
            workdir=workdir,
            kill_signal=signal.Signals[f"SIG{args.signal}"],
            nginx_exe=nginx,
        )
        stack.enter_context(_signals_raise())
        stack.callback(demo.stop)
        try:
            doc = demo.run()
        except DemoError as exc:
            print(f"scale-demo: {exc}", file=sys.stderr)
            return 2
        doc["checks"] = demo.checks
        doc["ok"] = all(c["ok"] for c in demo.checks)
    print_report(doc)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0 if doc["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
