"""Service benchmark: end-to-end latency against the in-process pipeline, and batching's throughput gain.

    python bench/service_bench.py [--model MODEL.onnx] [--requests 100] [--duration 10] [--concurrency 16]

Prints, from one run on this machine (both servers up at once, every measurement split into
alternating rounds so that other load on the machine weighs on both sides of each ratio):

1. in-process decode + preprocess + inference + rank, per image (PNG RGB +
   16-bit PNG depth; and raw pixels), median over ``--requests``;
2. ``grasp-serve`` (a subprocess) at concurrency 1: HTTP multipart with the
   same PNGs, gRPC ``Detect`` with raw pixels; median latency and the ratio to (1);
3. throughput at ``--concurrency`` for ``--duration`` seconds, batching on
   (the default settings) against off (``GRASP_MAX_BATCH_SIZE=1``), HTTP and
   gRPC raw, and the batch-size histogram of the batching server.

Model: ``--model``, else the bundled default model, else a stand-in built by
``tests/tiny_model.py`` (a 5-layer 96-channel conv stack, about as costly as
EfficientNet-Lite0 fp32 here); the output says which.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import grpc
import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


from service.grpc_gen.grasp.v1 import grasp_pb2 as pb  # noqa: E402
from service.grpc_gen.grasp.v1 import grasp_pb2_grpc as pb_grpc  # noqa: E402
from service.pipeline import decode_images, prepare, rank  # noqa: E402
from service.runtime import OnnxRuntime  # noqa: E402
from service.settings import DEFAULT_MODEL, Settings  # noqa: E402
from tests.launcher import ServeProcess  # noqa: E402

CORNELL = REPO.parent / "shared" / "data" / "cornell" / "01"
MSG = 16 * 1024 * 1024


def pick_model(arg: Path | None, tmp: Path) -> tuple[Path, str]:
    if arg is not None:
        return arg, f"--model {arg}"
    if DEFAULT_MODEL.exists():
        return DEFAULT_MODEL, f"bundled default model {DEFAULT_MODEL}"
    from tests.tiny_model import LABELS, make_model

    path = make_model(tmp, "multigrasp", LABELS, name="standin", width=96)
    return path, "stand-in: tests/tiny_model.py multigrasp conv stack, width 96 (no default model exists yet)"


def inputs() -> tuple[bytes, bytes, np.ndarray, np.ndarray, str]:
    """640x480 PNG RGB and 16-bit PNG depth (mm), and the same as raw arrays."""
    if (CORNELL / "pcd0100r.png").exists():
        rgb_png = (CORNELL / "pcd0100r.png").read_bytes()
        depth_m = cv2.imread(str(CORNELL / "pcd0100d.tiff"), cv2.IMREAD_UNCHANGED)
        what = "Cornell pcd0100 (depth TIFF re-encoded as 16-bit PNG, mm)"
    else:
        from tests.service_harness import png, scene

        rgb, depth_mm = scene()
        rgb_png, depth_m = png(rgb), depth_mm.astype(np.float32) / 1000
        what = "synthetic 640x480 scene"
    depth_mm = np.clip(np.nan_to_num(depth_m) * 1000, 0, 65535).astype(np.uint16)
    depth_png = cv2.imencode(".png", depth_mm)[1].tobytes()
    rgb = cv2.imdecode(np.frombuffer(rgb_png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1].copy()
    return rgb_png, depth_png, rgb, depth_mm, what


def samples_ms(fn: Callable[[], object], n: int, warmup: int = 3) -> list[float]:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000)
    return times


class Served(ServeProcess):
    """``grasp-serve`` on free ports (tests/launcher.py); ``grpc`` here is the ``host:port`` gRPC address."""

    def __init__(self, model: Path, env: dict[str, str]) -> None:
        super().__init__(model, env=env, ready_timeout_s=120)
        self.start()
        self.grpc = self.grpc_addr

    def batch_histogram(self) -> dict[str, float]:
        return {
            labels.get("le", name.removeprefix("grasp_batch_size_")): v
            for name, labels, v in self.metric_samples()
            if name.startswith("grasp_batch_size")
        }

    def close(self) -> None:
        self.stop(60)


def http_body(rgb_png: bytes, depth_png: bytes) -> tuple[bytes, dict[str, str]]:
    req = httpx.Request("POST", "http://x/", files={"rgb": ("r.png", rgb_png), "depth": ("d.png", depth_png)})
    return req.read(), {"content-type": req.headers["content-type"]}


def raw_request(rgb: np.ndarray, depth_mm: np.ndarray) -> pb.DetectRequest:
    h, w = depth_mm.shape
    return pb.DetectRequest(
        rgb=pb.Image(raw=pb.RawImage(data=rgb.tobytes(), height=h, width=w, channels=3, dtype=pb.DTYPE_UINT8)),
        depth=pb.Image(raw=pb.RawImage(data=depth_mm.tobytes(), height=h, width=w, channels=1, dtype=pb.DTYPE_UINT16)),
    )


def throughput(make_call: Callable[[], Callable[[], None]], concurrency: int, duration: float) -> tuple[float, int]:
    """Closed loop: ``concurrency`` threads call as fast as they can for ``duration`` s. -> (req/s, errors)."""
    stop = time.monotonic() + duration
    counts = [0] * concurrency
    errors = [0] * concurrency

    def worker(i: int) -> None:
        call = make_call()
        while time.monotonic() < stop:
            try:
                call()
                counts[i] += 1
            except Exception:
                errors[i] += 1

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(concurrency)]
    t0 = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sum(counts) / (time.monotonic() - t0), sum(errors)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path)
    ap.add_argument("--requests", type=int, default=100, help="latency samples per measurement")
    ap.add_argument("--duration", type=float, default=12.0, help="seconds per throughput measurement")
    ap.add_argument("--concurrency", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=4, help="alternating rounds each measurement is split into")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="service_bench_"))
    model, model_what = pick_model(args.model, tmp)
    rgb_png, depth_png, rgb, depth_mm, data_what = inputs()
    print(f"model: {model_what}")
    print(f"input: {data_what}; rgb PNG {len(rgb_png) / 1e3:.0f} kB, depth PNG {len(depth_png) / 1e3:.0f} kB")
    print(f"cpus: {os.cpu_count()}, load average before: {os.getloadavg()[0]:.2f}")

    settings = Settings()
    rt = OnnxRuntime(model, settings)

    def in_process(rgb_in: object, depth_in: object) -> Callable[[], object]:
        def run() -> object:
            r, d = decode_images(rgb_in, depth_in)  # type: ignore[arg-type]
            x, box = prepare(r, d, rt.card)
            out = rt.predict(x[None])
            return rank({k: v[0] for k, v in out.items()}, box, rt.card, 5)

        return run

    spec = rt.spec
    zeros = np.zeros((1, spec.channels, spec.input_size, spec.input_size), np.float32)
    body, headers = http_body(rgb_png, depth_png)
    req = raw_request(rgb, depth_mm)
    # Both servers run from the start (an idle one costs nothing) and every measurement is taken in
    # alternating rounds, so that other work on this machine weighs on both sides of each ratio alike.
    servers = {"on": Served(model, {}), "off": Served(model, {"GRASP_MAX_BATCH_SIZE": "1"})}
    try:
        http_c = httpx.Client(base_url=servers["on"].http, timeout=30)
        grpc_ch = grpc.insecure_channel(servers["on"].grpc, options=[("grpc.max_send_message_length", MSG)])
        stub = pb_grpc.GraspDetectorStub(grpc_ch)

        def http_once() -> None:
            r = http_c.post("/v1/grasp", content=body, headers=headers)
            assert r.status_code == 200, r.text

        lat: dict[str, list[float]] = {k: [] for k in ("png", "raw", "infer", "http", "grpc")}
        n = max(1, args.requests // args.rounds)
        for _ in range(args.rounds):
            lat["png"] += samples_ms(in_process(rgb_png, depth_png), n)
            lat["http"] += samples_ms(http_once, n)
            lat["raw"] += samples_ms(in_process(rgb, depth_mm), n)
            lat["grpc"] += samples_ms(lambda: stub.Detect(req, timeout=30), n)
            lat["infer"] += samples_ms(lambda: rt.predict(zeros), n)
        http_c.close()
        grpc_ch.close()
        med = {k: statistics.median(v) for k, v in lat.items()}

        def make_http(srv: Served) -> Callable[[], Callable[[], None]]:
            def make() -> Callable[[], None]:
                c = httpx.Client(base_url=srv.http, timeout=30)

                def call() -> None:
                    if c.post("/v1/grasp", content=body, headers=headers).status_code != 200:
                        raise RuntimeError("non-200")

                return call

            return make

        def make_grpc(srv: Served) -> Callable[[], Callable[[], None]]:
            def make() -> Callable[[], None]:
                ch = grpc.insecure_channel(srv.grpc, options=[("grpc.max_send_message_length", MSG)])
                stub = pb_grpc.GraspDetectorStub(ch)
                return lambda: stub.Detect(req, timeout=30) and None

            return make

        done: dict[tuple[str, str], list[float]] = {}
        errors: dict[tuple[str, str], int] = {}
        seg = args.duration / args.rounds
        for _ in range(args.rounds):
            for proto, maker in (("http", make_http), ("grpc", make_grpc)):
                for mode in ("on", "off"):
                    rps, err = throughput(maker(servers[mode]), args.concurrency, seg)
                    done.setdefault((proto, mode), []).append(rps)
                    errors[(proto, mode)] = errors.get((proto, mode), 0) + err
        hist = servers["on"].batch_histogram()
    finally:
        for srv in servers.values():
            srv.close()

    rounds = f"{args.rounds} alternating rounds"
    print()
    print(f"latency, concurrency 1, median of {n * args.rounds} ({rounds}):")
    print(f"  in-process decode+preprocess+inference+rank, PNG:   {med['png']:7.2f} ms")
    print(f"  in-process validate+preprocess+inference+rank, raw: {med['raw']:7.2f} ms")
    print(f"  in-process inference alone (batch 1):               {med['infer']:7.2f} ms")
    r_http, r_grpc = med["http"] / med["png"], med["grpc"] / med["raw"]
    print(f"  HTTP multipart PNG:  {med['http']:7.2f} ms = {r_http:.2f}x in-process (target <= 1.3x)")
    print(f"  gRPC raw pixels:     {med['grpc']:7.2f} ms = {r_grpc:.2f}x in-process (target <= 1.2x)")
    print(f"throughput at concurrency {args.concurrency}, {args.duration:.0f} s per mode ({rounds}):")
    for proto in ("http", "grpc"):
        on, off = statistics.mean(done[(proto, "on")]), statistics.mean(done[(proto, "off")])
        per_round = ", ".join(
            f"{a / max(b, 1e-9):.2f}" for a, b in zip(done[(proto, "on")], done[(proto, "off")], strict=True)
        )
        print(
            f"  {proto:4s} batching on {on:7.1f} req/s, off {off:7.1f} req/s = {on / max(off, 1e-9):.2f}x"
            f" (target >= 1.5x; per round {per_round}); errors {errors[(proto, 'on')]} / {errors[(proto, 'off')]}"
        )
    count = hist.get("count", 0.0)
    mean = hist.get("sum", 0) / max(count, 1)
    print(f"batch sizes of the batching server (all its load): {count:.0f} batches, mean {mean:.2f}")
    prev = 0.0
    for le, v in hist.items():
        if le in ("count", "sum", "created"):
            continue
        if v - prev:
            print(f"  <= {le:>5s}: {v - prev:.0f}")
        prev = v
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
