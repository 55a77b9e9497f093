"""grasp-detect: one real image through the bundled model, ranked grasps printed, an overlay PNG of the input's size."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from export import detect


def run_detect(rgb: Path, depth: Path, out: Path, *extra: str) -> int:
    return detect.main(detect.get_args_parser().parse_args([str(rgb), str(depth), "--out", str(out), *extra]))


def test_detect_cornell_writes_overlay_of_input_size(
    cornell_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rgb, depth = cornell_root / "01" / "pcd0100r.png", cornell_root / "01" / "pcd0100d.tiff"
    out = tmp_path / "overlay.png"
    assert run_detect(rgb, depth, out, "--top-k", "4") == 0
    img = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    src = cv2.imread(str(rgb), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.shape == src.shape == (480, 640, 3)
    assert np.abs(img.astype(int) - src.astype(int)).max() > 100, "nothing was drawn"
    text = capsys.readouterr().out
    rows = [line.split() for line in text.splitlines() if re.match(r"^\s+\d+\s+\d\.\d{3}\s", line)]
    assert [int(r[0]) for r in rows] == [1, 2, 3, 4]
    scores = [float(r[1]) for r in rows]
    assert scores == sorted(scores, reverse=True)
    assert "categories:" in text


def test_detect_jacquard_json(jacquard_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rgb = sorted(jacquard_root.rglob("*_RGB.png"))[0]
    depth = rgb.with_name(rgb.name.replace("_RGB.png", "_perfect_depth.tiff"))
    out = tmp_path / "j.png"
    assert run_detect(rgb, depth, out, "--json") == 0
    assert cv2.imread(str(out)).shape == (1024, 1024, 3)
    import json

    body = json.loads(capsys.readouterr().out.split("\nwrote ")[0])
    assert len(body["grasps"]) == 5
    g = body["grasps"][0]
    assert 0 <= g["x"] < 1024 and 0 <= g["y"] < 1024 and np.array(g["corners"]).shape == (4, 2)
    assert len(body["categories"]) == 8


def test_detect_rejects_mismatched_images(cornell_root: Path, jacquard_root: Path, tmp_path: Path) -> None:
    rgb = cornell_root / "01" / "pcd0100r.png"
    depth = sorted(jacquard_root.rglob("*_perfect_depth.tiff"))[0]
    out = tmp_path / "x.png"
    assert run_detect(rgb, depth, out) == 1
    assert not out.exists()
