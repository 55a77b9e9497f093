"""The pure pipeline steps and the runtime, in-process (no servers)."""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.card import load_card
from service.errors import BadInput, TooLarge
from service.pipeline import Camera, decode_images, grasp_poses, prepare, rank
from service.runtime import ModelLoadError, OnnxRuntime
from service.settings import Settings
from tests.service_harness import png, scene
from tests.tiny_model import CLASS, GRASP, INPUT, LABELS, make_model


@pytest.mark.parametrize(("head", "labels"), [("direct", None), ("direct", LABELS), ("multigrasp", None)])
def test_every_head_variant_runs_and_maps_to_image_pixels(tmp_path: Path, head: str, labels: list[str] | None) -> None:
    rt = OnnxRuntime(make_model(tmp_path, head, labels), Settings(intra_op_threads=1))
    assert rt.card.onnx.input == INPUT and rt.card.onnx.grasp_output == GRASP
    rgb, depth = scene(800, 600)
    x, box = prepare(*decode_images(png(rgb), png(depth)), rt.card)
    out = rt.predict(np.stack([x, x]))
    assert set(out) == ({"grasp", "class_logits"} if labels else {"grasp"})
    row = {k: v[1] for k, v in out.items()}
    params, scores, cats = rank(row, box, rt.card, top_k=10)
    if head == "direct":
        assert params.shape == (1, 5) and scores.tolist() == [1.0]
        # direct outputs x, y as fractions of the network input: check the crop mapping by hand.
        g = row["grasp"]
        s = box.side / box.out_size
        assert params[0, 0] == pytest.approx(box.x0 + (g[0] * 224 + 0.5) * s - 0.5)
        assert params[0, 1] == pytest.approx(box.y0 + (g[1] * 224 + 0.5) * s - 0.5)
    else:
        assert params.shape == (10, 5) and np.all(np.diff(scores) <= 0)
    assert [c for c, _ in cats] == ([] if not labels else sorted(LABELS, key=lambda c: -dict(cats)[c]))


def test_card_names_wrong_output_fails_to_load(tmp_path: Path) -> None:
    path = make_model(tmp_path, "multigrasp", LABELS)
    card_path = path.with_suffix(".json")
    card = json.loads(card_path.read_text())
    card["onnx"]["class_output"] = "no_such_output"
    card_path.write_text(json.dumps(card))
    with pytest.raises(ModelLoadError, match="no_such_output"):
        OnnxRuntime(path)
    card["onnx"]["class_output"] = CLASS
    card["preprocess"]["input_size"] = 300
    card_path.write_text(json.dumps(card))
    with pytest.raises(ModelLoadError, match="input shape"):
        OnnxRuntime(path)
    assert load_card(card_path).spec().input_size == 300


def test_poses_back_project_through_the_intrinsics() -> None:
    depth = np.full((100, 200), 0.5, np.float32)
    depth[40:60, 150:170] = 0.0  # a hole at the second grasp's centre
    cam = Camera(fx=100.0, fy=50.0, cx=100.0, cy=50.0)
    params = np.array([[120.0, 30.0, math.pi / 2, 10.0, 40.0], [160.0, 50.0, 0.0, 4.0, 4.0]])
    first, second = grasp_poses(params, depth, cam, "table")
    assert first is not None and second is None
    assert (first.x, first.y, first.z) == pytest.approx((0.1, -0.2, 0.5))
    # Closing along image y: 40 px at z 0.5 with fy 50 is 0.4 m; yaw stays a quarter turn.
    assert first.width == pytest.approx(0.4)
    assert first.yaw == pytest.approx(math.pi / 2)
    assert first.frame_id == "table"
    with pytest.raises(BadInput):
        Camera(fx=-1, fy=1, cx=0, cy=0)


def test_decode_images_checks() -> None:
    rgb, depth = scene(64, 48)
    a, d = decode_images(rgb, depth)  # raw arrays work too
    assert a.shape == (48, 64, 3) and d.dtype == np.float32 and d.max() == pytest.approx(0.9)
    with pytest.raises(BadInput, match="depth is"):
        decode_images(rgb, depth[:10])
    with pytest.raises(BadInput, match="no valid pixel"):
        decode_images(rgb, np.zeros_like(depth))
    with pytest.raises(TooLarge):
        decode_images(rgb, depth, max_pixels=100)


def test_settings_from_environment_and_flags(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GRASP_MAX_BATCH_SIZE", "3")
    monkeypatch.setenv("GRASP_HTTP_PORT", "9001")
    s = Settings()
    assert (s.max_batch_size, s.http_port, s.host) == (3, 9001, "127.0.0.1")
    assert Settings(max_batch_size=7).max_batch_size == 7  # explicit values (the CLI's flags) win


def test_corrupted_images_are_bad_input_never_a_crash() -> None:
    rgb, depth = scene(64, 48)
    rgb_png, depth_png = png(rgb), png(depth)
    tiff = cv2.imencode(".tiff", depth.astype(np.float32) / 1000)[1].tobytes()
    jpg = cv2.imencode(".jpg", rgb)[1].tobytes()
    buf = io.BytesIO()
    np.save(buf, depth)
    rng = np.random.default_rng(0)
    for base in (rgb_png, depth_png, tiff, jpg, buf.getvalue()):
        for i in range(40):
            b = bytearray(base)
            if i % 2:
                b = b[: rng.integers(1, len(b))]
            else:
                for _ in range(4):
                    b[rng.integers(0, min(len(b), 96))] = rng.integers(0, 256)
            for args in ((bytes(b), depth_png), (rgb_png, bytes(b))):
                # TooLarge is a BadInput too; any other exception fails the test.
                with contextlib.suppress(BadInput):
                    decode_images(*args)


def test_lanes_share_the_cores_between_their_sessions(tmp_path: Path) -> None:
    path = make_model(tmp_path, "multigrasp", LABELS)
    cores = Settings().cpu_threads(0)
    one, two = Settings(), Settings(inference_lanes=2)
    assert one.intra_op() == cores and two.intra_op() == max(1, cores // 2)
    assert Settings(inference_lanes=2, intra_op_threads=3).intra_op() == 3  # an explicit count wins
    rt = OnnxRuntime(path, two)
    assert rt.session.get_session_options().intra_op_num_threads == two.intra_op()
    # A request alone gets all the cores (a second session) where the lanes split them; same answers.
    x = np.random.default_rng(0).normal(size=(1, 3, 224, 224)).astype(np.float32)
    if cores > 1:
        assert rt._alone is not None and rt._alone.get_session_options().intra_op_num_threads == cores
    for role, arr in rt.predict(x).items():
        np.testing.assert_allclose(rt.predict_alone(x)[role], arr, rtol=1e-5, atol=1e-5)
    assert OnnxRuntime(path, one)._alone is None
