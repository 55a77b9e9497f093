"""``grasp-loadtest``: latency percentiles, throughput and errors of a grasp server under load.

    grasp-loadtest --target http://127.0.0.1:8000 --concurrency 4 --duration 10
    grasp-loadtest --target grpc://127.0.0.1:50051 --stream --concurrency 2 --duration 10
    grasp-loadtest --target http://127.0.0.1:8000 --concurrency 8 --duration 10 --rate 50 --json out.json
    grasp-loadtest --target grpc://127.0.0.1:50051 --concurrency 1 --duration 5 --sweep 1,2,4,8 --json sweep.json

Closed loop (the default): ``--concurrency`` workers each send a request,
wait for its answer and send the next. Open loop (``--rate R``): requests
arrive on a fixed schedule of R per second whatever the server does, and each
latency counts from the request's scheduled time, so an overloaded server
shows as latency and errors, not as a client that quietly slowed down (no
coordinated omission). ``--concurrency`` is then the number of connections
(HTTP keep-alive pool, gRPC channels) or streams (``--stream``) the
arrivals are spread over; HTTP opens more connections as needed, up to
``--max-inflight``.

Payloads are the real frames under ``--data`` (Cornell or Jacquard layout),
sent over HTTP as their own PNG + TIFF bytes, or generated synthetic
640 x 480 frames (PNG + 16-bit PNG depth); over gRPC raw pixels by default
(``--encoding encoded`` for the files' bytes). Each body is built once, before
the run, so the client's encoding cost is not in the measurement. A warm-up
(``--warmup``, not counted) precedes the measured ``--duration``; requests
still in flight at its end are waited for (each has a ``--timeout``) so that
every request sent is counted: ``sent == answered + errors``.

The result keys (``--json OUT``) are documented in :mod:`grasp_client.loadstats`.
"""

from grasp_client.loadstats import OK_STATUSES
from grasp_client.loadtest.cli import cli, get_args_parser, main
from grasp_client.loadtest.config import LoadConfig
from grasp_client.loadtest.payloads import load_frames, with_sequence
from grasp_client.loadtest.plot import plot_sweep
from grasp_client.loadtest.run import run_load

__all__ = [
    "OK_STATUSES",
    "LoadConfig",
    "cli",
    "get_args_parser",
    "load_frames",
    "main",
    "plot_sweep",
    "run_load",
    "with_sequence",
]
