"""Service benchmark: the served pipeline against the model and the bare pipeline, stage by stage, in one run.

    python -m bench.service_bench [--model MODEL.onnx] [--requests 60] [--rounds 3] [--duration 6]
                                   [--streams 8] [--clients 16] [--profile docs/results/profiles] [--json OUT]

Two ``grasp-serve`` processes run side by side for the whole run (127.0.0.1, free ports): ``on`` with the
default settings and ``off`` with ``GRASP_MAX_BATCH_SIZE=1``; every measurement is split into ``--rounds``
alternating rounds, so that other load on this shared machine weighs on both sides of each ratio.

1. **model**: the model alone in onnxruntime (the server's own session settings, ``OnnxRuntime``), batch
   1 to 16: ms per batch and images/s; its batch-1 time and its best images/s.
2. **latency at concurrency 1**, each transport against the same work done in-process (the *bare
   pipeline*: ``decode_stored`` + ``prepare`` + ``predict`` + ``rank`` on the same bytes or arrays), and
   the *minimal pipeline* of issue 27 on the same files (bench/minimal_pipeline.py: ``cv2.imdecode``, the
   centred crop and resize, a linear depth channel, the model, an argmax; no ``rank``): HTTP
   multipart, HTTP JSON (base64), gRPC ``Detect`` raw pixels and encoded files, one gRPC ``StreamDetect``
   stream of raw frames (one frame in flight, so its latency is per frame). For each, the server's own
   breakdown, mean ms per request from its ``grasp_stage_duration_seconds`` (the stages of ``timing_ms``
   plus what they miss: ``receive`` the body, ``parse`` multipart/JSON/protobuf, ``handoff`` between
   threads, ``encode`` the answer), the server's own request time, and what is left: the client and
   the sockets.
3. **streams**: ``--streams`` raw ``StreamDetect`` streams (one frame in flight each) for ``--duration``
   seconds: frames/s against the model's best images/s, and the server's CPU per frame thread by thread
   (bench/threadcpu.py: the model, the event loop, decode + preprocess, postprocess, gRPC's C core).
4. **batching**: ``--clients`` closed-loop HTTP multipart clients, and as many gRPC raw ``Detect``
   clients, against ``on`` and ``off``: req/s and their ratio, beside the model's own batching gain;
   the server's CPU per answer thread by thread; ``on``'s batch sizes.
5. **ceilings**: for each of issue 13's targets, what this run's own figures leave room for: the bare pipeline on raw
   arrays against the model's batch-1 time (a stream cannot be faster than the work it runs); the CPU
   per frame that 0.7x of the model's best leaves on these cores, against what server and client spent;
   the gain batching would give if it cut the model's CPU per answer to the model alone's cheapest and
   nothing else.
   Then the **issue 27 targets** (bench/service_targets.py): one raw stream's p50 beyond the model's batch-1 time
   against that time (<= 0.6x), HTTP multipart's p50 against the minimal pipeline's (<= 1.4x), and on
   ``--streams`` streams the server's CPU per frame outside the model against the model alone's cheapest CPU
   per image (<= 0.5x); each ratio with the raw figures it comes from, also under ``targets_issue27`` in
   ``--json``.
6. ``--profile DIR``: py-spy flame graphs of the ``on`` server under load from ``--profile-clients``
   clients for ``--profile-seconds`` each: ``DIR/{http-multipart,http-json,grpc-raw,grpc-encoded}.svg``.

Payload: Cornell ``pcd0100`` (``../shared/data/cornell/01``) as stored: PNG RGB (402 kB) and float32 TIFF
depth (1.2 MB); raw: uint8 RGB and float32 metres (2.1 MB). Without the data: a synthetic 640 x 480
scene (PNG + 16-bit PNG). Model: ``--model``, else the bundled default model; the output names it.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench.minimal_pipeline import minimal
from bench.provenance import provenance
from bench.service_bench_harness import (
    BATCHES,
    STAGE_ORDER,
    TRANSPORTS,
    LoadCPU,
    NullGrpc,
    Payload,
    Served,
    StreamCaller,
    batch_counts,
    callers,
    closed_loop,
    cpu_line,
    delta,
    fmt_ms,
    measured_loop,
    payload,
    request_mean,
    samples_ms,
    stage_means,
)
from bench.service_targets import issue27, print_issue27
from bench.threadcpu import model_and_rest, python_thread_names
from service.card import ModelCard
from service.inputs import decode_stored, prepare
from service.postprocess import rank
from service.runtime import OnnxRuntime
from service.settings import DEFAULT_MODEL, Settings

Curve = dict[tuple[str, int], list[tuple[float, float, float]]]


def get_args_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path)
    ap.add_argument("--requests", type=int, default=60, help="latency samples per transport (over all rounds)")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds each measurement is split into")
    ap.add_argument("--duration", type=float, default=6.0, help="seconds per throughput measurement (all rounds)")
    ap.add_argument("--streams", type=int, default=8)
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--profile", type=Path, help="write py-spy flame graphs of the server under load here")
    ap.add_argument("--profile-seconds", type=float, default=8.0)
    ap.add_argument("--profile-clients", type=int, default=8)
    ap.add_argument("--skip", default="", help="comma list of sections to skip: latency,streams,batching")
    ap.add_argument("--env", action="append", default=[], help="KEY=VALUE for both servers (GRASP_...)")
    ap.add_argument("--json", type=Path, help="write every figure here (with command, note, date and commit)")
    ap.add_argument("--note", default="", help="the result's one-sentence note (docs/results/INDEX.md)")
    ap.add_argument(
        "--baseline",
        type=Path,
        help="another checkout (e.g. the main branch): its grasp-serve, default settings, runs beside the others "
        "for HTTP multipart and one gRPC stream at concurrency 1 and for HTTP at --clients",
    )
    return ap


class ModelAlone:
    """The model alone in three set-ups: one run at a time on 1 thread and on every core, and one
    single-threaded run per core side by side (what GRASP_INFERENCE_LANES does). Its batch-1 time and
    best images/s are the best of them, whatever the servers are set to."""

    def __init__(self, model: Path, x1: np.ndarray) -> None:
        self.cores = cores = Settings().cpu_threads(0)
        self.rts = {1: OnnxRuntime(model, Settings(intra_op_threads=1)), cores: OnnxRuntime(model, Settings())}
        self.setups = {"1 thread": (1, 1), f"{cores} threads": (cores, 1), f"{cores} x 1 thread": (1, cores)}
        self.xs = {b: np.ascontiguousarray(np.broadcast_to(x1, (b, *x1.shape))) for b in BATCHES}

    def rate(self, setup: str, b: int, runs: int) -> tuple[float, float, float]:
        """(ms per batch, images/s, CPU ms per image) of ``runs`` batches of ``b`` per side-by-side run.

        CPU is this process's (every thread: onnxruntime's own too); the servers are idle meanwhile.
        """
        threads, side = self.setups[setup]
        run = self.rts[threads].predict
        x = self.xs[b]
        run(x)
        c0 = time.process_time()
        if side == 1:
            t = statistics.median(samples_ms(lambda: run(x), runs, warmup=0))
            return t, b * 1000 / t, (time.process_time() - c0) * 1000 / (runs * b)
        go = threading.Barrier(side + 1)
        per: list[float] = []

        def loop() -> None:
            go.wait()
            per.extend(samples_ms(lambda: run(x), runs, warmup=0))

        workers = [threading.Thread(target=loop) for _ in range(side)]
        for w in workers:
            w.start()
        go.wait()
        t0 = time.perf_counter()
        for w in workers:
            w.join()
        wall = time.perf_counter() - t0
        return statistics.median(per), side * runs * b / wall, (time.process_time() - c0) * 1000 / (side * runs * b)

    def round(self, curve: Curve, runs: int = 24) -> None:
        for setup in self.setups:
            for b in BATCHES:
                curve.setdefault((setup, b), []).append(self.rate(setup, b, max(2, runs // b)))


@dataclass
class ModelFigures:
    """Section 1's figures, which the later sections are measured against."""

    b1_ms: float
    best_img_s: float
    best_setup: str
    best_b: int
    gains: dict[str, float]
    cpu_floor: float  # CPU ms per image of the model alone at its cheapest (min over set-ups and batch sizes)


@dataclass
class Bench:
    """What every section uses: the arguments, the payload, the model alone and the servers."""

    args: argparse.Namespace
    skip: set[str]
    p: Payload
    alone: ModelAlone
    servers: dict[str, Served]
    names: dict[str, dict[int, str]]
    null: NullGrpc
    base_kinds: tuple[str, ...]

    @property
    def on(self) -> Served:
        return self.servers["on"]


def bare(rt: OnnxRuntime, card: ModelCard, rgb_in: Any, depth_in: Any) -> Callable[[], object]:
    """The bare pipeline on one frame, in-process."""

    def run() -> object:
        r, d = decode_stored(rgb_in, depth_in)  # what the server runs (depth converted where used)
        x, box = prepare(r, d, card)
        out = rt.predict_alone(x[None])  # what the server runs for a request that is alone
        return rank({k: v[0] for k, v in out.items()}, box, card, 5)

    return run


def describe(model: Path, card: ModelCard, p: Payload, env: dict[str, str]) -> dict[str, Any]:
    """The run's header: model, payload, machine and the servers' effective settings (printed and returned)."""
    result: dict[str, Any] = {
        "model": {
            "path": str(model),
            "name": card.name,
            "version": card.version,
            "head": card.head,
            "backbone": card.backbone,
            "precision": card.onnx.precision,
            "sha256": card.onnx.sha256,
        },
        "payload": p.what,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "cpus": os.cpu_count(),
        "load_before": os.getloadavg()[0],
        "env": env,
    }
    print(f"model: {model} ({card.name} {card.version}, {card.backbone} {card.head} head, {card.onnx.precision})")
    print(
        f"payload: {p.what}; multipart body {len(p.multipart) / 1e6:.2f} MB, "
        f"raw request {p.raw_req.ByteSize() / 1e6:.2f} MB"
    )
    print(f"cpus: {os.cpu_count()}, load average before: {os.getloadavg()[0]:.2f}; server env {env or 'defaults'}")
    eff = Settings(**{k.removeprefix("GRASP_").lower(): v for k, v in env.items()})
    result["server"] = {
        "inference_lanes": eff.inference_lanes,
        "intra_op_threads": eff.intra_op(),
        "max_batch_size": eff.max_batch_size,
        "max_batch_delay_ms": eff.max_batch_delay_ms,
        "intra_op_spinning": eff.intra_op_spinning,
        "preprocess_workers": eff.cpu_threads(eff.preprocess_workers),
    }
    print("server 'on': " + ", ".join(f"{k} {v}" for k, v in result["server"].items()) + "; 'off': max_batch_size 1")
    sys.stdout.flush()
    return result


Latency = tuple[dict[str, list[float]], dict[str, dict[Any, float]], int]


def measure_rounds(b: Bench, rt: OnnxRuntime, card: ModelCard) -> tuple[Curve, Latency]:
    """Sections 1 and 2, measured in alternating rounds: the model curve, and the latency samples with the
    server's stage sums per transport (and the samples per round)."""
    args, skip, p, on = b.args, b.skip, b.p, b.on
    curve: Curve = {}
    lat: dict[str, list[float]] = {k: [] for k in ("bare-bytes", "bare-raw", "minimal", "null-stream", *TRANSPORTS)}
    lat.update({f"base {k}": [] for k in b.base_kinds})
    stage_d: dict[str, dict[Any, float]] = {k: {} for k in TRANSPORTS}
    n = max(1, args.requests // args.rounds)
    made = {k: callers(k, on, p)() for k in TRANSPORTS} if "latency" not in skip else {}
    if "latency" not in skip:
        made.update({f"base {k}": callers(k, b.servers["base"], p)() for k in b.base_kinds})
        null_stream = StreamCaller(f"127.0.0.1:{b.null.port}", p.raw_req)
        made["null-stream"] = (null_stream, null_stream.close)
    for _ in range(args.rounds):
        b.alone.round(curve)
        if "latency" in skip:
            continue
        lat["bare-bytes"] += samples_ms(bare(rt, card, p.rgb_bytes, p.depth_bytes), n)
        lat["bare-raw"] += samples_ms(bare(rt, card, p.rgb, p.depth), n)
        lat["minimal"] += samples_ms(minimal(rt, p.rgb_bytes, p.depth_bytes), n)
        lat["null-stream"] += samples_ms(made["null-stream"][0], n)
        for k in TRANSPORTS:
            call = made[k][0]
            call()  # warm (a stream opens on its first frame)
            before = on.samples()
            lat[k] += samples_ms(call, n, warmup=0)
            for key, v in delta(on.samples(), before).items():
                stage_d[k][key] = stage_d[k].get(key, 0.0) + v
        for k in b.base_kinds:
            made[f"base {k}"][0]()
            lat[f"base {k}"] += samples_ms(made[f"base {k}"][0], n, warmup=0)
    for _, close in made.values():
        close()
    return curve, (lat, stage_d, n)


def report_model(b: Bench, curve: Curve, result: dict[str, Any]) -> ModelFigures:
    """Section 1: the model alone, batch 1 to 16 in each set-up (medians over the rounds)."""
    setups = b.alone.setups
    ms_of = {k: statistics.median(m for m, _, _ in v) for k, v in curve.items()}
    ips_of = {k: statistics.median(r for _, r, _ in v) for k, v in curve.items()}
    cpu_of = {k: statistics.median(c for _, _, c in v) for k, v in curve.items()}
    # (the side-by-side set-up has no batch-1 time of its own: each of its runs shares the cores)
    b1_setup = min((st for st in setups if setups[st][1] == 1), key=lambda st: ms_of[(st, 1)])
    best_setup, best_b = max(ips_of, key=lambda k: ips_of[k])
    model_b1_ms, model_best = ms_of[(b1_setup, 1)], ips_of[(best_setup, best_b)]
    result["model_curve"] = {
        f"{st} b{bs}": {"ms": ms_of[(st, bs)], "img_s": ips_of[(st, bs)], "cpu_ms_per_img": cpu_of[(st, bs)]}
        for st, bs in curve
    }
    print(f"\n1. the model alone (onnxruntime through OnnxRuntime), median of {b.args.rounds} rounds:")
    print("   batch" + "".join(f"{st + ': ms, img/s, CPU ms/img':>36s}" for st in setups))
    for bs in BATCHES:
        cells = "".join(f"{ms_of[(st, bs)]:11.2f} {ips_of[(st, bs)]:11.1f} {cpu_of[(st, bs)]:13.2f}" for st in setups)
        print(f"   {bs:5d}{cells}")
    gains = {st: max(ips_of[(st, bs)] for bs in BATCHES) / ips_of[(st, 1)] for st in setups}
    print(
        f"   batch-1 time {model_b1_ms:.2f} ms ({b1_setup}); best {model_best:.1f} img/s ({best_setup}, batch "
        f"{best_b}); best batch against batch 1: " + ", ".join(f"{st} {g:.2f}x" for st, g in gains.items())
    )
    floor_at = min(cpu_of, key=lambda k: cpu_of[k])
    print(f"   cheapest CPU per image: {cpu_of[floor_at]:.2f} ms ({floor_at[0]}, batch {floor_at[1]})")
    result["model"].update(
        {
            "b1_ms": model_b1_ms,
            "b1_setup": b1_setup,
            "best_img_s": model_best,
            "best": [best_setup, best_b],
            "batching_gain": gains,
            "cpu_floor_ms_per_img": cpu_of[floor_at],
            "cpu_floor_at": list(floor_at),
        }
    )
    return ModelFigures(model_b1_ms, model_best, best_setup, best_b, gains, cpu_of[floor_at])


#: Each transport's bare pipeline, and the (protocol, method) of its requests in the server's metrics.
BARE_OF = {
    "http-multipart": "bare-bytes",
    "http-json": "bare-bytes",
    "grpc-encoded": "bare-bytes",
    "grpc-raw": "bare-raw",
    "grpc-stream": "bare-raw",
}
METHOD_OF = {
    "http-multipart": ("http", "POST /v1/grasp"),
    "http-json": ("http", "POST /v1/grasp"),
    "grpc-raw": ("grpc", "Detect"),
    "grpc-encoded": ("grpc", "Detect"),
    "grpc-stream": ("grpc", "StreamDetect.frame"),
}


def report_latency(b: Bench, latency: Latency, fig: ModelFigures, result: dict[str, Any]) -> None:
    """Section 2: latency at concurrency 1, each transport against the bare pipeline and the model."""
    args = b.args
    lat, stage_d, n = latency
    med = {k: statistics.median(v) for k, v in lat.items() if v}
    mean = {k: statistics.fmean(v) for k, v in lat.items() if v}
    print(f"\n2. latency at concurrency 1, median of {n * args.rounds} ({args.rounds} alternating rounds):")
    print(f"   bare pipeline in-process, bytes (decode+preprocess+inference+rank): {med['bare-bytes']:6.2f} ms")
    print(f"   bare pipeline in-process, raw arrays:                                {med['bare-raw']:6.2f} ms")
    print(f"   minimal pipeline in-process, files (cv2 decode, crop, resize, model): {med['minimal']:6.2f} ms")
    print(f"   gRPC alone, a stream to a server doing nothing (null_grpc.py):     {med['null-stream']:6.2f} ms")
    result["latency"] = {"bare-bytes": med["bare-bytes"], "bare-raw": med["bare-raw"], "minimal": med["minimal"]}
    result["latency"]["null-stream"] = med["null-stream"]
    hdr = "".join(f"{s[:9]:>10s}" for s in (*STAGE_ORDER, "encode"))
    print(f"   {'transport':15s}{'p50':>8s}{'/bare':>7s}{'/model':>7s}{'mean':>8s}{'server':>8s}{'rest':>7s}{hdr}")
    for k in TRANSPORTS:
        st = stage_means(stage_d[k])
        srv_ms = request_mean(stage_d[k], *METHOD_OF[k])
        # gRPC serialises the answer after the handler returns: add it to the server's time.
        enc = st.get("encode", 0.0) if k.startswith("grpc") else 0.0
        srv_total = None if srv_ms is None else srv_ms + enc
        rest = None if srv_total is None else mean[k] - srv_total
        r_bare, r_model = med[k] / med[BARE_OF[k]], med[k] / fig.b1_ms
        cells = "".join(f"{fmt_ms(st.get(s)):>10s}" for s in (*STAGE_ORDER, "encode"))
        print(
            f"   {k:15s}{med[k]:8.2f}{r_bare:6.2f}x{r_model:6.2f}x{mean[k]:8.2f}{fmt_ms(srv_total):>8s}"
            f"{fmt_ms(rest):>7s}{cells}"
        )
        result["latency"][k] = {
            "p50_ms": med[k],
            "mean_ms": mean[k],
            "vs_bare": r_bare,
            "vs_model_b1": r_model,
            "server_ms": srv_total,
            "client_and_sockets_ms": rest,
            "stages_ms": st,
        }
    for k in b.base_kinds:
        base_p50 = statistics.median(lat[f"base {k}"])
        print(
            f"   baseline {args.baseline} {k}: p50 {base_p50:.2f} ms "
            f"(this checkout {med[k]:.2f} ms = {med[k] / base_p50:.2f}x)"
        )
        result["latency"][f"baseline {k}"] = base_p50
    print("   (stages: the server's mean ms per request; server: its own request time; rest: mean - server,")
    print("    i.e. the client and the sockets. Issue 13's targets: HTTP multipart <= 1.3x bare; stream <= 1.3x")
    print("    model b1; issue 27's: below)")


def section_streams(b: Bench, fig: ModelFigures, result: dict[str, Any]) -> None:
    """Section 3: ``--streams`` raw streams against the model's best (measured between the rounds)."""
    args, on = b.args, b.on
    fps: list[float] = []
    best_rates: list[float] = []
    errs = 0
    seg = args.duration / args.rounds
    stream_cpu = LoadCPU()
    for _ in range(args.rounds):
        best_rates.append(b.alone.rate(fig.best_setup, fig.best_b, max(3, 48 // fig.best_b))[1])
        f, e = measured_loop(callers("grpc-stream", on, b.p), args.streams, seg, on, b.names["on"], stream_cpu)
        fps.append(f)
        errs += e
    f_mean, m_mean = statistics.fmean(fps), statistics.fmean(best_rates)
    print(f"\n3. {args.streams} raw StreamDetect streams, one frame in flight each, {args.duration:.0f} s:")
    per = ", ".join(f"{a:.0f}/{c:.0f}" for a, c in zip(fps, best_rates, strict=True))
    print(
        f"   {f_mean:.1f} frames/s = {f_mean / m_mean:.2f}x the model's best ({m_mean:.1f} img/s, {fig.best_setup}"
        f" batch {fig.best_b}, measured between the rounds; issue 13's target >= 0.7x); errors {errs}; "
        f"rounds fps/model {per}"
    )
    per_frame, client_ms = stream_cpu.server_ms(), stream_cpu.client_ms()
    print("   " + cpu_line(per_frame, "frame", f_mean) + f"; client {client_ms:.1f}")
    result["streams"] = {
        "server_cpu_ms_per_frame": per_frame,
        "client_cpu_ms_per_frame": client_ms,
        "streams": args.streams,
        "fps": f_mean,
        "model_best_img_s": m_mean,
        "model_best_batch": fig.best_b,
        "ratio": f_mean / m_mean,
        "errors": errs,
        "rounds": list(zip(fps, best_rates, strict=True)),
    }
    sys.stdout.flush()


def batch_sizes_line(buckets: dict[str, float]) -> str:
    """The batches of each size, from the cumulative buckets of ``grasp_batch_size``."""
    sizes = []
    prev = 0.0
    for le, v in sorted(buckets.items(), key=lambda kv: float(kv[0])):
        if v - prev:
            sizes.append(f"<={le.removesuffix('.0')}: {v - prev:.0f}")
        prev = v
    return ", ".join(sizes)


def section_batching(b: Bench, fig: ModelFigures, result: dict[str, Any]) -> None:
    """Section 4: ``--clients`` closed-loop clients against ``on`` and ``off`` (and ``base``)."""
    args, on = b.args, b.on
    seg = args.duration / args.rounds
    got: dict[tuple[str, str], list[float]] = {}
    errors: dict[tuple[str, str], int] = {}
    load_cpu: dict[tuple[str, str], LoadCPU] = {}
    before = on.samples()
    for _ in range(args.rounds):
        for kind in ("http-multipart", "grpc-raw"):
            for mode in ("on", "off", "base") if kind == "http-multipart" and args.baseline else ("on", "off"):
                srv, acc = b.servers[mode], load_cpu.setdefault((kind, mode), LoadCPU())
                rps, e = measured_loop(callers(kind, srv, b.p), args.clients, seg, srv, b.names.get(mode, {}), acc)
                got.setdefault((kind, mode), []).append(rps)
                errors[(kind, mode)] = errors.get((kind, mode), 0) + e
    nb, mean_b, buckets = batch_counts(delta(on.samples(), before))
    model_gain = fig.gains[f"{b.alone.cores} threads"]
    print(
        f"\n4. batching at {args.clients} clients, {args.duration:.0f} s per mode ({args.rounds} alternating rounds):"
    )
    result["batching"] = {"clients": args.clients, "model_gain": model_gain}
    for kind in ("http-multipart", "grpc-raw"):
        r_on, r_off = statistics.fmean(got[(kind, "on")]), statistics.fmean(got[(kind, "off")])
        per = ", ".join(f"{x / max(y, 1e-9):.2f}" for x, y in zip(got[(kind, "on")], got[(kind, "off")], strict=True))
        print(
            f"   {kind:15s} on {r_on:6.1f} req/s, off (GRASP_MAX_BATCH_SIZE=1) {r_off:6.1f} req/s "
            f"= {r_on / max(r_off, 1e-9):.2f}x"
            f" (per round {per}); errors {errors[(kind, 'on')]}/{errors[(kind, 'off')]}"
        )
        by_mode = {m: load_cpu[(kind, m)].server_ms() for m in ("on", "off")}
        c = {m: (sum(by_mode[m].values()), load_cpu[(kind, m)].client_ms()) for m in ("on", "off")}
        print(
            f"   {'':15s} CPU ms per answer, server / client: on {c['on'][0]:.1f} / {c['on'][1]:.1f}, "
            f"off {c['off'][0]:.1f} / {c['off'][1]:.1f}"
        )
        for m in ("on", "off"):
            print(f"   {'':15s} {m:3s} " + cpu_line(by_mode[m], "answer", statistics.fmean(got[(kind, m)])))
        result["batching"][kind] = {
            "server_cpu_ms_per_answer_by_thread": by_mode,
            "on": r_on,
            "off": r_off,
            "ratio": r_on / max(r_off, 1e-9),
            "rounds": per,
            "cpu_ms_per_answer": {"server_on": c["on"][0], "client_on": c["on"][1]}
            | {"server_off": c["off"][0], "client_off": c["off"][1]},
        }
    if args.baseline:
        r_base = statistics.fmean(got[("http-multipart", "base")])
        r_on = result["batching"]["http-multipart"]["on"]
        print(f"   baseline {args.baseline} http-multipart: {r_base:6.1f} req/s (this checkout {r_on / r_base:.2f}x)")
        result["batching"]["baseline http-multipart"] = r_base
    print(
        "   the model's own gain from batching (its best batch against batch 1): "
        + ", ".join(f"{st} {g:.2f}x" for st, g in fig.gains.items())
        + "; issue 13's target for HTTP >= 1.5x"
    )
    print(f"   'on' ran {nb:.0f} batches, mean size {mean_b:.2f}: {batch_sizes_line(buckets)}")
    result["batching"]["on_batches"] = {"count": nb, "mean": mean_b}
    sys.stdout.flush()


def ceilings(result: dict[str, Any], model_b1_ms: float, model_cpu_floor: float, cores: int) -> dict[str, Any]:
    """What each unmet target leaves room for, from this run's own figures (printed as section 5)."""
    out: dict[str, Any] = {}
    lines = []
    if "latency" in result:
        bare, null = result["latency"]["bare-raw"], result["latency"]["null-stream"]
        out["stream_floor_ratio"] = (bare + null) / model_b1_ms
        lines.append(
            f"one stream: the work on the raw arrays in-process (the bare pipeline, {bare:.2f} ms) plus gRPC's "
            f"round trip with no work behind it ({null:.2f} ms) is {bare + null:.2f} ms = "
            f"{(bare + null) / model_b1_ms:.2f}x the model's batch-1 time (target 1.3x); a frame in flight alone "
            "cannot overlap the two"
        )
    if "streams" in result:
        st = result["streams"]
        want = 0.7 * st["model_best_img_s"]
        budget = cores * 1000 / want
        model, rest = model_and_rest(st["server_cpu_ms_per_frame"])
        out["streams_cpu_budget_ms_per_frame"] = budget
        lines.append(
            f"{st['streams']} streams: 0.7x is {want:.1f} frames/s, which leaves {budget:.1f} CPU ms per frame on "
            f"{cores} cores for server and client together; spent: model {model:.1f}, the rest of the server "
            f"{rest:.1f}, the client {st['client_cpu_ms_per_frame']:.1f} (the model alone at its cheapest: "
            f"{model_cpu_floor:.1f} per image)"
        )
    if "batching" in result and "http-multipart" in result["batching"]:
        off = result["batching"]["http-multipart"]["server_cpu_ms_per_answer_by_thread"]["off"]
        model, rest = model_and_rest(off)
        total = model + rest
        ceiling = total / (rest + model_cpu_floor)
        out["batching_http_ceiling"] = ceiling
        lines.append(
            f"batching, HTTP: 'off' spends {total:.1f} server CPU ms per answer, {model:.1f} of them in the model; "
            f"if batching cut the model's share to its cheapest ({model_cpu_floor:.1f}) and nothing else, and both "
            f"modes kept the cores busy, 'on' would gain {ceiling:.2f}x (target 1.5x)"
        )
    if lines:
        print("\n5. what issue 13's unmet targets leave room for (this run's figures):")
        for line in lines:
            print("   " + line)
    return out


def section_profiles(b: Bench) -> None:
    """Section 6: py-spy flame graphs of the ``on`` server under load, one per transport."""
    args, on = b.args, b.on
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    args.profile.mkdir(parents=True, exist_ok=True)
    print(f"\n6. py-spy flame graphs, {args.profile_clients} clients, {args.profile_seconds:.0f} s each:")
    for kind in ("http-multipart", "http-json", "grpc-raw", "grpc-encoded"):
        out = args.profile / f"{kind}.svg"
        rec = subprocess.Popen(
            [spy, "record", "--pid", str(on.pid), "--output", str(out), "--duration",
             str(round(args.profile_seconds)), "--rate", "200", "--nonblocking"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        time.sleep(0.5)
        rps, e = closed_loop(callers(kind, on, b.p), args.profile_clients, args.profile_seconds - 1.0)
        _, err = rec.communicate(timeout=args.profile_seconds + 60)
        ok = out.exists() and rec.returncode == 0
        print(f"   {kind:15s} {rps:6.1f} req/s, errors {e}: {out if ok else 'py-spy failed: ' + err[-300:]}")


def main(args: argparse.Namespace) -> int:
    skip = set(filter(None, args.skip.split(",")))
    env = dict(kv.split("=", 1) for kv in args.env)
    model = args.model or DEFAULT_MODEL
    rt = OnnxRuntime(model, Settings(**{k.removeprefix("GRASP_").lower(): v for k, v in env.items()}))
    card = rt.card
    p = payload()
    result = describe(model, card, p, env)

    alone = ModelAlone(model, prepare(p.rgb, p.depth, card)[0])  # a real frame: some kernels' speed depends on it
    servers = {"on": Served(model, env), "off": Served(model, {**env, "GRASP_MAX_BATCH_SIZE": "1"})}
    null = NullGrpc()
    # The pools' threads and onnxruntime's exist once a server is ready (service/pools.py).
    names = {m: python_thread_names(srv.pid) for m, srv in servers.items()}
    base_kinds = ("http-multipart", "grpc-stream") if args.baseline else ()
    if args.baseline:
        servers["base"] = Served(model, {}, cwd=args.baseline.resolve())
    b = Bench(args, skip, p, alone, servers, names, null, base_kinds)
    try:
        curve, latency = measure_rounds(b, rt, card)
        fig = report_model(b, curve, result)
        if "latency" not in skip:
            report_latency(b, latency, fig, result)
        sys.stdout.flush()
        if "streams" not in skip:
            section_streams(b, fig, result)
        if "batching" not in skip:
            section_batching(b, fig, result)
        result["ceilings"] = ceilings(result, fig.b1_ms, fig.cpu_floor, alone.cores)
        result["targets_issue27"] = issue27(result)
        print_issue27(result["targets_issue27"])
        sys.stdout.flush()
        if args.profile is not None:
            section_profiles(b)
    finally:
        for srv in servers.values():
            srv.close()
        null.close()

    result["load_after"] = os.getloadavg()[0]
    print(f"\nload average after: {os.getloadavg()[0]:.2f}")
    if args.json is not None:
        command = shlex.join(["python", "-m", "bench.service_bench", *sys.argv[1:]])
        note = args.note or f"service benchmark of {result['model']['name']} {result['model']['version']}"
        # provenance's date (YYYY-MM-DD) for the index; the run's own time stays under "started".
        result = {
            **provenance(command, note),
            "started": result.get("date"),
            **{k: v for k, v in result.items() if k != "date"},
        }
        args.json.write_text(json.dumps(result, indent=2))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main(get_args_parser().parse_args()))
