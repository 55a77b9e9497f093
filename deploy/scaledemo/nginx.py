"""nginx for the scale demo: the compose template rendered with envsubst, its main config, the process."""

from __future__ import annotations

import grp
import json
import os
import pwd
import re
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

from scaledemo.processes import DemoError, free_port, port_open, stop_process
from scaledemo.replica import Replica

HERE = Path(__file__).resolve().parents[1]  # deploy/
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
                if all(port_open(p) for p in (self.http_port, self.grpc_port)):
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
            stop_process(self.proc, grace_s=5)
