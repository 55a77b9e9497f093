"""CPU time of a running server, thread by thread, summed by what each thread does.

    names = python_thread_names(pid)          # once, after start-up: the pools' threads all exist by then
    before = thread_cpu(pid)
    ...                                       # load
    by_role(before, thread_cpu(pid), names)   # {"model": 12.1, "event loop": 2.3, ...} in seconds

Python 3.11 gives every thread the process's own OS name, so the Python names (``preprocess_0``,
``inference_0``; service/pools.py) come from ``py-spy dump``, which reads them out of the process. Threads
it does not list have no Python state: onnxruntime's intra-op workers (named like the process) and gRPC's
C-core threads (``event_engine``, ``grpc_global_tim``). Without py-spy, or without the right to attach to
the process, every Python thread counts as ``other python``.

A request that is alone runs the model in the thread that preprocessed it (``MicroBatcher.try_inline``), so
at low load part of the model's CPU counts as ``decode + preprocess``; under load requests batch and it
does not.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import psutil

#: (role, prefixes of Python thread names), first match wins; the names are service/detector.py's pools'.
ROLES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("event loop", ("MainThread",)),
    ("decode + preprocess", ("preprocess_", "depth_")),
    ("postprocess", ("postprocess_",)),
    ("model: inference threads", ("inference_",)),
)
#: Threads without Python state whose OS name is the process's: onnxruntime's intra-op thread pool.
NATIVE_MODEL = "model: onnxruntime workers"
GRPC_CORE = "grpc core"
OTHER = "other python"
#: The roles whose CPU is the model's.
MODEL_ROLES = ("model: inference threads", NATIVE_MODEL)


def model_and_rest(ms: dict[str, float]) -> tuple[float, float]:
    """CPU figures by role (any unit) -> (the model's, everything else's)."""
    model = sum(ms.get(k, 0.0) for k in MODEL_ROLES)
    return model, sum(ms.values()) - model


_DUMP_LINE = re.compile(r'^Thread (\d+) \([^)]*\): "(.*)"$', re.M)


def python_thread_names(pid: int) -> dict[int, str]:
    """Native thread id -> Python thread name, from ``py-spy dump``; ``{}`` when py-spy cannot attach."""
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    try:
        out = subprocess.run([spy, "dump", "--pid", str(pid)], capture_output=True, text=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        return {}
    return {int(tid): name for tid, name in _DUMP_LINE.findall(out)}


def thread_cpu(pid: int) -> dict[int, tuple[str, float]]:
    """Thread id -> (its OS name, user + system CPU seconds so far) for every thread of ``pid``."""
    proc = psutil.Process(pid)
    out = {}
    for t in proc.threads():
        try:
            comm = psutil.Process(t.id).name()  # on Linux a thread id is a /proc entry of its own
        except psutil.Error:
            comm = ""
        out[t.id] = (comm, t.user_time + t.system_time)
    return out


def role_of(tid: int, comm: str, process_name: str, names: dict[int, str]) -> str:
    name = names.get(tid)
    if name is None:
        if not names:  # no py-spy: Python threads cannot be told apart
            return OTHER if comm == process_name else GRPC_CORE
        return NATIVE_MODEL if comm == process_name else GRPC_CORE
    for role, prefixes in ROLES:
        if name.startswith(prefixes):
            return role
    return OTHER


def by_role(
    before: dict[int, tuple[str, float]], after: dict[int, tuple[str, float]], names: dict[int, str], pid: int
) -> dict[str, float]:
    """CPU seconds spent between two :func:`thread_cpu` snapshots, summed by role (threads that ended in
    between are lost; the server's pools never end a thread)."""
    process_name = psutil.Process(pid).name()
    out: dict[str, float] = {}
    for tid, (comm, cpu) in after.items():
        role = role_of(tid, comm, process_name, names)
        out[role] = out.get(role, 0.0) + cpu - before.get(tid, (comm, 0.0))[1]
    return out
