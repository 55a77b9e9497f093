"""Issue 27's targets (bench/service_targets.py) from recorded figures, and the minimal pipeline they hold HTTP
against (bench/minimal_pipeline.py) on a real Cornell frame and the bundled model."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bench.minimal_pipeline import minimal, minimal_input
from bench.service_targets import issue27, print_issue27
from bench.threadcpu import GRPC_CORE, NATIVE_MODEL, OTHER
from service.inputs import decode_images, prepare
from service.runtime import OnnxRuntime
from service.settings import DEFAULT_MODEL, Settings


def recorded(stream_p50: float = 17.0, by_role: dict[str, float] | None = None) -> dict[str, Any]:
    """The parts of a service_bench --json result that the targets read."""
    return {
        "model": {
            "b1_ms": 10.0,
            "b1_setup": "2 threads",
            "cpu_floor_ms_per_img": 12.5,
            "cpu_floor_at": ["1 thread", 8],
        },
        "latency": {
            "bare-bytes": 11.0,
            "minimal": 9.2,
            "grpc-stream": {"p50_ms": stream_p50},
            "http-multipart": {"p50_ms": 18.4},
        },
        "streams": {
            "streams": 8,
            "server_cpu_ms_per_frame": by_role
            if by_role is not None
            else {
                "model: inference threads": 5.0,
                NATIVE_MODEL: 15.0,
                "event loop": 3.0,
                "decode + preprocess": 2.0,
                GRPC_CORE: 1.25,
            },
        },
    }


def test_ratios_from_the_raw_figures(capsys: pytest.CaptureFixture[str]) -> None:
    t = issue27(recorded())
    assert set(t) == {"stream", "http", "streams_cpu"}
    assert t["stream"]["ratio"] == pytest.approx((17.0 - 10.0) / 10.0)
    assert t["stream"]["figures"] == {"stream_p50_ms": 17.0, "model_b1_ms": 10.0, "model_b1_setup": "2 threads"}
    assert (t["stream"]["target"], t["stream"]["met"]) == (0.6, False)
    assert t["http"]["ratio"] == pytest.approx(18.4 / 9.2)
    assert (t["http"]["target"], t["http"]["met"]) == (1.4, False)
    cpu = t["streams_cpu"]
    # Outside the model: the event loop, decode + preprocess and gRPC's core, 6.25 ms; its floor 12.5 ms.
    assert cpu["figures"]["server_cpu_ms_per_frame_outside_model"] == pytest.approx(6.25)
    assert cpu["figures"]["server_cpu_ms_per_frame_in_model"] == pytest.approx(20.0)
    assert cpu["ratio"] == pytest.approx(0.5)
    assert (cpu["target"], cpu["met"]) == (0.5, True)  # at the target is met
    print_issue27(t)
    out = capsys.readouterr().out
    assert "issue 27 targets" in out and "0.70x, target <= 0.6x: NOT met" in out and "0.50x, target <= 0.5x: met" in out


def test_met_unknown_and_skipped() -> None:
    assert issue27(recorded(stream_p50=15.0))["stream"]["met"] is True
    # Without py-spy's names no thread is the model's: the split says nothing, so neither does the target.
    blind = issue27(recorded(by_role={OTHER: 20.0, GRPC_CORE: 2.0}))["streams_cpu"]
    assert blind["met"] is None and blind["figures"]["server_cpu_ms_per_frame_outside_model"] == 22.0
    res = recorded()
    del res["streams"]
    assert set(issue27(res)) == {"stream", "http"}
    del res["latency"]
    assert issue27(res) == {}


def test_minimal_pipeline_on_a_cornell_frame(cornell_root: Path) -> None:
    rgb_file = (cornell_root / "01" / "pcd0100r.png").read_bytes()
    depth_file = (cornell_root / "01" / "pcd0100d.tiff").read_bytes()
    rt = OnnxRuntime(DEFAULT_MODEL, Settings(intra_op_threads=1))
    spec = rt.spec
    x = minimal_input(rgb_file, depth_file, spec)
    served, _ = prepare(*decode_images(rgb_file, depth_file), rt.card)
    assert x.shape == served.shape == (spec.channels, spec.input_size, spec.input_size) and x.dtype == np.float32
    # The same crop, resize and normalisation of the colour as the service's, from OpenCV's decode.
    np.testing.assert_allclose(x[:2], served[:2], atol=1e-6)
    # The depth channel: 1 (far) to 255 (near) over the crop's valid pixels.
    levels = np.round((x[2] * spec.std[2] + spec.mean[2]) * 255)
    assert levels.min() == 1 and levels.max() == 255
    row, col = minimal(rt, rgb_file, depth_file)()
    grid = rt.predict(served[None])["grasp"].shape[2:]
    assert 0 <= row < grid[0] and 0 <= col < grid[1]
