"""A ``grasp-loadtest`` process of the scale demo (one phase's load)."""

from __future__ import annotations

import json
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from scaledemo.processes import DemoError, stop_process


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
            stop_process(self.proc, grace_s=2)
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
            stop_process(self.proc, grace_s=2)
        if self._log is not None and not self._log.closed:
            self._log.close()
