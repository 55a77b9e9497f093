"""Issue 27's targets, each a ratio of two figures of the same run of bench/service_bench.py (this machine's
speed drifts up to 2x within minutes, so only same-run ratios count).

    targets = issue27(result)   # result: service_bench's --json object, as far as the run got
    print_issue27(targets)

* ``stream``: one raw ``StreamDetect`` stream, one frame in flight: (its p50 - the model's batch-1 time) /
  the model's batch-1 time <= 0.6, i.e. what serving adds to a frame against what the model takes;
* ``http``: HTTP multipart (PNG + float32 TIFF) at concurrency 1: its p50 / the p50 of the minimal in-process
  pipeline (bench/minimal_pipeline.py), timed in the same alternating rounds, <= 1.4;
* ``streams_cpu``: ``--streams`` raw streams (the issue's: 8): the server's CPU per answered frame outside the
  model (bench/threadcpu.py: every thread but the model's) / the model alone's cheapest CPU per image (the
  minimum over its set-ups and batch sizes, measured in-process in the same run) <= 0.5.

Each entry: ``figures`` (the raw figures, ms), ``ratio``, ``target``, ``met`` (``None`` where the figures cannot
say: no thread could be named the model's, as without py-spy).
"""

from __future__ import annotations

from typing import Any

from bench.threadcpu import model_and_rest

TARGETS = {"stream": 0.6, "http": 1.4, "streams_cpu": 0.5}


def _entry(key: str, figures: dict[str, Any], ratio: float, what: str, known: bool = True) -> dict[str, Any]:
    return {
        "what": what,
        "figures": figures,
        "ratio": ratio,
        "target": TARGETS[key],
        "met": (ratio <= TARGETS[key]) if known else None,
    }


def issue27(result: dict[str, Any]) -> dict[str, Any]:
    """The targets the run's sections give figures for (none for a skipped section)."""
    out: dict[str, Any] = {}
    model = result["model"]
    lat = result.get("latency")
    if lat:
        b1, p50 = model["b1_ms"], lat["grpc-stream"]["p50_ms"]
        out["stream"] = _entry(
            "stream",
            {"stream_p50_ms": p50, "model_b1_ms": b1, "model_b1_setup": model["b1_setup"]},
            (p50 - b1) / b1,
            "one gRPC raw stream: (p50 - model batch-1) / model batch-1",
        )
        http, mini = lat["http-multipart"]["p50_ms"], lat["minimal"]
        out["http"] = _entry(
            "http",
            {"http_multipart_p50_ms": http, "minimal_p50_ms": mini},
            http / mini,
            "HTTP multipart, concurrency 1: p50 / minimal in-process pipeline p50",
        )
    st = result.get("streams")
    if st:
        in_model, outside = model_and_rest(st["server_cpu_ms_per_frame"])
        floor = model["cpu_floor_ms_per_img"]
        out["streams_cpu"] = _entry(
            "streams_cpu",
            {
                "streams": st["streams"],
                "server_cpu_ms_per_frame_outside_model": outside,
                "server_cpu_ms_per_frame_in_model": in_model,
                "model_cpu_floor_ms_per_img": floor,
                "model_cpu_floor_at": model["cpu_floor_at"],
            },
            outside / floor,
            f"{st['streams']} gRPC raw streams: server CPU per frame outside the model / model's cheapest per image",
            known=in_model > 0,
        )
    return out


def print_issue27(targets: dict[str, Any]) -> None:
    if not targets:
        return
    print("\nissue 27 targets (ratios of this run's own figures):")
    lines = {
        "stream": lambda f: (
            f"{f['stream_p50_ms']:.2f} ms p50, model batch-1 {f['model_b1_ms']:.2f} ms "
            f"({f['model_b1_setup']}): adds {f['stream_p50_ms'] - f['model_b1_ms']:.2f} ms"
        ),
        "http": lambda f: (
            f"{f['http_multipart_p50_ms']:.2f} ms p50 against the minimal pipeline's {f['minimal_p50_ms']:.2f} ms"
        ),
        "streams_cpu": lambda f: (
            f"{f['server_cpu_ms_per_frame_outside_model']:.1f} CPU ms per frame outside the "
            f"model (in it {f['server_cpu_ms_per_frame_in_model']:.1f}) against the model alone's cheapest "
            f"{f['model_cpu_floor_ms_per_img']:.1f} per image ({f['model_cpu_floor_at'][0]}, batch "
            f"{f['model_cpu_floor_at'][1]})"
        ),
    }
    for key, t in targets.items():
        met = {True: "met", False: "NOT met", None: "unknown (no thread named the model's: py-spy?)"}[t["met"]]
        print(f"   {t['what']}: {lines[key](t['figures'])}")
        print(f"      = {t['ratio']:.2f}x, target <= {t['target']}x: {met}")
