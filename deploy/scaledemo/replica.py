"""One ``grasp-serve`` replica of the scale demo, and what its ``/metrics`` say it answered."""

from __future__ import annotations

import contextlib
import os
import re
import subprocess
import threading
import time
from pathlib import Path
from typing import TextIO

from prometheus_client.parser import text_string_to_metric_families

from scaledemo.processes import DemoError, http_get, stop_process, tool_path

READY_LINE = re.compile(r"ready to accept: http=(?P<http_host>\S+):(?P<http>\d+) grpc=(?P<grpc_host>\S+):(?P<grpc>\d+)")
#: ``grasp_request_duration_seconds`` ``method`` labels of detection requests, by what they count for.
DETECT_METHODS = {"http": ("POST /v1/grasp",), "grpc": ("Detect",), "stream": ("StreamDetect.frame",)}
OK = {"http": "200", "grpc": "OK", "stream": "OK"}


class Replica:
    def __init__(self, name: str, model: Path | None, logs: Path) -> None:
        self.name = name
        self.log_path = logs / f"{name}.log"
        self.http_port = 0
        self.grpc_port = 0
        self._ready_line = threading.Event()
        cmd = [tool_path("grasp-serve"), "--host", "127.0.0.1", "--http-port", "0", "--grpc-port", "0"]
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
                if http_get(f"http://{self.http_addr}/readyz")[0] == 200:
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
        status, text = http_get(f"http://{self.http_addr}/metrics")
        if status != 200:
            raise DemoError(f"{self.name} /metrics answered {status}")
        return answered_from_metrics(text)

    def stop(self) -> None:
        stop_process(self.proc, grace_s=10)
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
