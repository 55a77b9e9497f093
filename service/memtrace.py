"""Opt-in attribution of the server's Python allocations (tracemalloc), for memory questions under a soak.

Off unless ``tracemalloc_frames`` > 0 (``GRASP_TRACEMALLOC_FRAMES``; then ``tracemalloc_file`` is required).
Then ``grasp-serve`` starts tracemalloc with that many frames per allocation once it has imported its modules and
before it loads the model (what the modules hold, some 30 MB of code and constants, is not traced), and each
SIGUSR1 appends one JSON line to ``tracemalloc_file`` (``bench/soak.py --tracemalloc N`` sends them at each
window end; by hand: ``kill -USR1 PID``). One line (:meth:`MemTrace.dump`)::

    {"seq": 1, "time": UNIX_S, "frames": N,
     "traced_current_bytes": ..., "traced_peak_bytes": ...,   # peak since the previous line (or the start)
     "imports_bytes": ...,                                     # held by later imports: not in the lists
     "traces": ..., "tracemalloc_overhead_bytes": ...,         # allocations listed; what tracing itself holds
     "rss_bytes": ...,                                         # /proc/self/statm at the same moment (Linux)
     "malloc": {"arena_bytes", "mmap_bytes", "in_use_bytes", "free_bytes"} | null,   # glibc mallinfo2
     "top_lines": [{"site": "service/x.py:12", "size_bytes", "count"}, ...],        # by the allocating line
     "top_tracebacks": [{"frames": ["service/x.py:12", ...], "size_bytes", "count"}, ...]}  # innermost first

Sizes are what is allocated and still held when the line is written, largest first (:data:`TOP` of each).
tracemalloc sees Python's allocators and numpy's array buffers (numpy reports them to it), each at the Python line
that asked (OpenCV's results are numpy arrays: traced); it does not see native allocations: onnxruntime's arenas,
OpenCV's own working buffers, grpc's core, thread stacks, nor the allocator's free-but-kept pages. ``malloc`` (glibc
only) counts what went through ``malloc``, native and Python's larger blocks alike: ``in_use`` held (``mmap`` of it
in chunks of their own), ``free`` kept in the arenas but not in use, ``arena`` + ``mmap`` obtained from the system;
RSS minus those and minus pymalloc's own arenas is code, stacks and the rest. Tracing slows every allocation, so a
traced server has a lower capacity than an untraced one.

The dump runs on a thread of its own (the event loop goes on serving); nothing here is imported by the serving
path, and :func:`start` returns ``None`` without touching tracemalloc when the setting is 0.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import tracemalloc

    from service.settings import Settings

log = logging.getLogger("service.memtrace")

#: The import machinery's frames: a trace with one of them among its frames was allocated by an import.
IMPORTS = "<frozen importlib._bootstrap"
#: Allocation sites kept per line, in each of ``top_lines`` and ``top_tracebacks``.
TOP = 25


class MemTrace:
    """tracemalloc running with ``frames`` frames; :meth:`dump` appends one line to ``path`` (module docstring)."""

    def __init__(self, frames: int, path: Path) -> None:
        import tracemalloc

        self.frames = frames
        self.path = path
        self.seq = 0
        self._lock = threading.Lock()
        self._prefixes = _path_prefixes()
        path.parent.mkdir(parents=True, exist_ok=True)
        tracemalloc.start(frames)

    def dump(self) -> dict[str, Any]:
        """Snapshot the traces, append their summary to :attr:`path` as one line, and return it."""
        import tracemalloc

        with self._lock:
            current, peak = tracemalloc.get_traced_memory()
            tracemalloc.reset_peak()  # the next line's peak is its own window's
            rss = _rss_bytes()
            malloc = _mallinfo()
            # What the imports hold (module code, constants) is a fixed size and would fill the top lists with
            # importlib's frames: it is one total, and the lists are of the rest. Grouped first, then each group's
            # frames looked at once: tracemalloc.Filter(all_frames=True) would fnmatch every frame of every trace
            # (3 times slower on a loaded server).
            own = (tracemalloc.__file__, __file__)
            stats = [
                st
                for st in tracemalloc.take_snapshot().statistics("traceback")
                if st.traceback[-1].filename not in own
                and not any(f.filename.startswith(IMPORTS) for f in st.traceback)
            ]
            by_line: dict[tracemalloc.Frame, list[int]] = {}
            for st in stats:
                size_count = by_line.setdefault(st.traceback[-1], [0, 0])
                size_count[0] += st.size
                size_count[1] += st.count
            lines = sorted(by_line.items(), key=lambda kv: kv[1][0], reverse=True)
            self.seq += 1
            line = {
                "seq": self.seq,
                "time": time.time(),
                "frames": self.frames,
                "traced_current_bytes": current,
                "traced_peak_bytes": peak,
                "imports_bytes": max(0, current - sum(st.size for st in stats)),
                "traces": sum(st.count for st in stats),
                "tracemalloc_overhead_bytes": tracemalloc.get_tracemalloc_memory(),
                "rss_bytes": rss,
                "malloc": malloc,
                "top_lines": [
                    {"site": self._site(frame), "size_bytes": size, "count": count}
                    for frame, (size, count) in lines[:TOP]
                ],
                "top_tracebacks": [
                    {
                        "frames": [self._site(f) for f in reversed(st.traceback)],
                        "size_bytes": st.size,
                        "count": st.count,
                    }
                    for st in stats[:TOP]
                ],
            }
            del stats, by_line, lines
            # JSON has no newline of its own: a reader takes a line once its newline is there (read_dumps).
            with self.path.open("a") as f:
                f.write(json.dumps(line) + "\n")
            return line

    def dump_in_thread(self) -> None:
        """:meth:`dump` on a thread of its own, which ends with it: a snapshot of a loaded server takes a while,
        and the event loop keeps serving meanwhile (a pool thread would stay and change the thread counts)."""
        threading.Thread(target=self._dump_or_log, name="memtrace-dump", daemon=True).start()

    def _dump_or_log(self) -> None:
        try:
            self.dump()
        except Exception:
            log.exception("tracemalloc dump to %s failed", self.path)

    def stop(self) -> None:
        import tracemalloc

        tracemalloc.stop()

    def _site(self, frame: tracemalloc.Frame) -> str:
        name = frame.filename
        for prefix in self._prefixes:
            if name.startswith(prefix):
                name = name[len(prefix) :]
                break
        return f"{name}:{frame.lineno}"


def start(settings: Settings) -> MemTrace | None:
    """Start tracing when ``settings.tracemalloc_frames`` > 0 (call it before loading the model); else ``None``."""
    if settings.tracemalloc_frames <= 0 or settings.tracemalloc_file is None:
        return None
    return MemTrace(settings.tracemalloc_frames, settings.tracemalloc_file)


def read_dumps(path: Path) -> list[dict[str, Any]]:
    """Every whole line :meth:`MemTrace.dump` has written to ``path`` so far (none if it does not exist yet)."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        return []
    return [json.loads(x) for x in text.split("\n")[:-1] if x]  # the part after the last newline is unfinished


def _path_prefixes() -> list[str]:
    """Import roots, longest first, so that sites read ``service/x.py`` or ``numpy/...``, not absolute paths."""
    roots = {os.path.abspath(p) for p in sys.path if p}
    return sorted((r.rstrip(os.sep) + os.sep for r in roots), key=len, reverse=True)


def _rss_bytes() -> int | None:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return None


def _mallinfo() -> dict[str, int] | None:
    """glibc's ``mallinfo2()`` over all arenas; ``None`` on another libc (or a glibc before 2.33)."""
    import ctypes
    import ctypes.util

    names = ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")

    class MallInfo2(ctypes.Structure):
        _fields_ = [(name, ctypes.c_size_t) for name in names]

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        fn = libc.mallinfo2
    except (OSError, AttributeError):
        return None
    fn.restype = MallInfo2
    m = fn()
    in_use = m.uordblks + m.hblkhd
    return {"arena_bytes": m.arena, "mmap_bytes": m.hblkhd, "in_use_bytes": in_use, "free_bytes": m.fordblks}
