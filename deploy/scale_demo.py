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
import json
import signal
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

# Run as a script (python deploy/scale_demo.py) or loaded from its path by a test: deploy/ holds the package.
if str(Path(__file__).resolve().parent) not in sys.path:
    sys.path.insert(0, str(Path(__file__).resolve().parent))

from scaledemo.demo import Demo
from scaledemo.nginx import find_nginx
from scaledemo.processes import DemoError
from scaledemo.report import print_report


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
