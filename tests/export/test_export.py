"""grasp-export: a small model from a short real training run -> ONNX + card, parity with torch, int8 close to fp32.

The model is an (ImageNet-initialised) EfficientNet-Lite0 at 64 px with a
2 x 2 MultiGrasp grid and a class head, trained for two epochs on the real
Cornell images by ``grasp-train`` itself (about 15 s on 2 cores).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import onnx
import pytest

from export import exporter
from export.images import find_records, network_inputs
from export.ort_session import make_session, run_batched
from export.parity import (
    FP32_ATOL,
    FP32_RTOL,
    INT8_MIN_AGREEMENT,
    fp32_parity,
    top_grasp_agreement,
    top_grasps,
    torch_outputs,
)
from service.card import load_card
from service.geometry import angle_difference
from service.preprocess import PreprocessSpec
from tests.conftest import REPO
from training.data.categories import CATEGORIES


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory, cornell_root: Path) -> Path:
    from training import train

    out = tmp_path_factory.mktemp("train")
    args = train.get_args_parser().parse_args(
        [
            "--data",
            f"cornell:{cornell_root}",
            "--out",
            str(out),
            "--backbone",
            "efficientnet_lite0",
            "--head",
            "multigrasp",
            "--classify",
            "--grid",
            "2",
            "--input-size",
            "64",
            "--epochs",
            "6",
            "--batch-size",
            "16",
            "--optimizer",
            "adamw",
            "--lr",
            "3e-3",  # 1e-3 left the 2 x 2 heatmap flat (cells within 0.01) on an AVX2-only CPU: ranks were ties
            "--val-fraction",
            "0",
            "--workers",
            "0",
            "--threads",
            "2",
            "--no-progress",
            "--no-plot",
            # the run these tests were written for: grasp-train's defaults before they became the recipe's
            *["--weight-decay", "1e-3", "--views", "1", "--backbone-lr-scale", "1", "--freeze-blocks", "0"],
            *["--depth-mode", "range", "--depth-dropout", "0"],
        ]
    )
    train.main(args)
    return out / "last.pt"


@pytest.fixture(scope="module")
def exported(checkpoint: Path, tmp_path_factory: pytest.TempPathFactory, cornell_root: Path) -> Path:
    out = tmp_path_factory.mktemp("export") / "small.onnx"
    args = [str(checkpoint), "--out", str(out), "--parity-data", str(cornell_root), "--name", "small"]
    assert exporter.main(exporter.get_args_parser().parse_args([*args, "--version", "t1"])) == 0
    return out


@pytest.fixture(scope="module")
def exported_int8(checkpoint: Path, tmp_path_factory: pytest.TempPathFactory, cornell_root: Path) -> Path:
    out = tmp_path_factory.mktemp("export8") / "small-int8.onnx"
    args = [str(checkpoint), "--out", str(out), "--int8", "--calib", str(cornell_root)]
    assert exporter.main(exporter.get_args_parser().parse_args(args)) == 0
    return out


def test_card_fields(exported: Path, checkpoint: Path) -> None:
    from training.models import read_checkpoint

    ckpt = read_checkpoint(checkpoint)
    raw = json.loads(exported.with_suffix(".json").read_text())
    card = load_card(exported)
    assert (card.name, card.version) == ("small", "t1")
    assert (card.backbone, card.head, card.grid) == ("efficientnet_lite0", "multigrasp", 2)
    assert card.categories == ckpt["categories"] == list(CATEGORIES)  # all 15, whichever the images hold
    spec = card.spec()
    assert spec == PreprocessSpec.from_dict(ckpt["preprocess"])
    assert (spec.input_size, spec.layout, spec.channels) == (64, "rgd", 3)
    assert raw["preprocess"]["mean"] == list(spec.mean) and raw["preprocess"]["std"] == list(spec.std)
    assert card.onnx.file == "small.onnx" and card.onnx.precision == "fp32"
    assert card.onnx.class_output == "class_logits" and card.onnx.opset >= 17
    assert card.onnx.sha256 == exporter.sha256_of(exported)
    assert card.training["epoch"] == 6
    assert card.training["datasets"] == ["cornell:../shared/data/cornell"]  # relative to the repository
    assert str(REPO.parent) not in exported.with_suffix(".json").read_text()  # no path of this machine
    assert card.depth == "required"  # trained with depth on every view
    assert card.training["config"]["num_classes"] == 15
    assert card.parity["fp32_vs_torch"]["ok"] is True
    assert card.parity["fp32_vs_torch"]["images"] == 32


def test_onnx_file_holds_no_path_of_this_machine(exported: Path, exported_int8: Path) -> None:
    for f in (exported, exported_int8):
        data = f.read_bytes()
        assert str(REPO.parent).encode() not in data and b"stack_trace" not in data


def test_onnx_graph_has_dynamic_batch_and_checks(exported: Path) -> None:
    model = onnx.load(str(exported))
    onnx.checker.check_model(model, full_check=True)
    (inp,) = model.graph.input
    dims = inp.type.tensor_type.shape.dim
    assert dims[0].dim_param and [d.dim_value for d in dims[1:]] == [3, 64, 64]
    assert [o.name for o in model.graph.output] == ["grasp", "class_logits"]
    assert not list(exported.parent.glob("*.data")), "weights must live inside the .onnx file"
    sess = make_session(exported)
    for n in (1, 3, 5):
        grasp, logits = sess.run(None, {"input": np.zeros((n, 3, 64, 64), np.float32)})
        assert grasp.shape == (n, 7, 2, 2) and logits.shape == (n, 15)


def test_parity_with_torch_on_real_images(exported: Path, checkpoint: Path, jacquard_root: Path) -> None:
    # Images the export's own check did not use (Jacquard), at a batch size it did not use.
    from training.models import load_checkpoint

    model, _ = load_checkpoint(checkpoint)
    spec = load_card(exported).spec()
    x = network_inputs(find_records(jacquard_root), spec, limit=12)
    ref = torch_outputs(model, x)
    got = run_batched(make_session(exported), x, batch_size=5)
    for k in ("grasp", "class_logits"):
        assert np.all(np.abs(got[k] - ref[k]) <= FP32_ATOL + FP32_RTOL * np.abs(ref[k])), k
    # The comparison is not vacuous: the outputs vary across images and a perturbation is caught.
    assert ref["grasp"].std(axis=0).max() > 1e-3
    bad = {k: v.copy() for k, v in got.items()}
    bad["grasp"][0, 3, 0, 0] += 0.05
    assert fp32_parity(bad, ref)["ok"] is False


def test_int8_close_to_fp32_on_real_images(exported: Path, exported_int8: Path, jacquard_root: Path) -> None:
    card = load_card(exported_int8)
    assert card.onnx.precision == "int8"
    agree = card.parity["int8_vs_fp32"]
    assert agree["top_grasp_agreement"] >= INT8_MIN_AGREEMENT and agree["calibration"]["images"] == 68
    ops = {n.op_type for n in onnx.load(str(exported_int8)).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    # Stated tolerance on the top grasp, on images outside the calibration set (Jacquard):
    # (a) the int8 top-ranked grasp matches the fp32 one under the rectangle metric on >= 80 % of images;
    # (b) where both rank the same cell first, its grasp moves by at most 3 network pixels (of 64), and its angle by
    #     at most 10 degrees on the median image (a cell whose sin/cos pair is near zero, an undecided angle, can
    #     swing further under any rounding; six epochs of a 2 x 2 grid leave a few such cells).
    x = network_inputs(find_records(jacquard_root), card.spec(), limit=16)
    f_out = run_batched(make_session(exported), x)
    q_out = run_batched(make_session(exported_int8), x)
    report = top_grasp_agreement(q_out, f_out, "multigrasp", 64)
    assert report["top_grasp_agreement"] >= 0.8, report
    f, q = top_grasps(f_out["grasp"], "multigrasp", 64), top_grasps(q_out["grasp"], "multigrasp", 64)
    same = np.array([np.argmax(a[0]) == np.argmax(b[0]) for a, b in zip(f_out["grasp"], q_out["grasp"], strict=True)])
    assert same.mean() >= 0.5, report
    centre = np.linalg.norm(f[same, :2] - q[same, :2], axis=1)
    angle = np.rad2deg(angle_difference(f[same, 2], q[same, 2]))
    assert centre.max() <= 3.0 and np.median(angle) <= 10.0, (centre, angle)
    # Not vacuous: the fp32 model's top grasp changes from image to image.
    assert np.ptp(f[:, 2]) > np.deg2rad(1.0) or np.ptp(f[:, :2], axis=0).max() > 1.0


def test_export_refuses_int8_without_calibration(
    checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "m.onnx"
    args = exporter.get_args_parser().parse_args([str(checkpoint), "--out", str(out), "--int8"])
    assert exporter.main(args) == 1
    assert "--calib" in capsys.readouterr().err
    assert not out.exists() and not out.with_suffix(".json").exists()


def test_export_needs_real_images_for_parity(checkpoint: Path, tmp_path: Path) -> None:
    from training.models import read_checkpoint, save_checkpoint

    ckpt = read_checkpoint(checkpoint)
    ckpt["data"] = {"datasets": [str(tmp_path / "nowhere")]}
    moved = tmp_path / "moved.pt"
    save_checkpoint(moved, ckpt)
    with pytest.raises(exporter.ExportError, match="--parity-data"):
        exporter.export_checkpoint(moved, tmp_path / "m.onnx", log=lambda *_: None)
    assert not (tmp_path / "m.onnx").exists()


def test_cli_lists_calibration_choices() -> None:
    with pytest.raises(SystemExit):
        exporter.get_args_parser().parse_args(["x.pt", "--out", "m.onnx", "--calib-method", "bogus"])
    assert isinstance(exporter.get_args_parser(), argparse.ArgumentParser)


def test_int8_agreement_accepts_a_grasp_the_reference_ties_with_its_top_one() -> None:
    ref = np.zeros((1, 7, 2, 2), np.float32)
    ref[0, 1:3] = 0.5  # every cell's grasp at its centre
    ref[0, 3:5] = 0.2  # h, w: a fifth of the input side, two cells' grasps apart by more than their size
    ref[0, 6] = 1.0  # cos: angle 0
    ref[0, 0] = [[0.0, -3.0], [-3.0, -0.01]]  # cells (0, 0) and (1, 1) within 0.0025 in probability
    test = ref.copy()
    test[0, 0] = [[-0.01, -3.0], [-3.0, 0.0]]  # the tie broken the other way
    assert top_grasp_agreement({"grasp": test}, {"grasp": ref}, "multigrasp", 64)["top_grasp_agreement"] == 1.0
    ref[0, 0, 1, 1] = -1.0  # now the reference prefers (0, 0) clearly: the other cell is a different grasp
    report = top_grasp_agreement({"grasp": test}, {"grasp": ref}, "multigrasp", 64)
    assert report["top_grasp_agreement"] == 0.0 and report["reference_ties"] == 0.0


@pytest.fixture(scope="module")
def dense_exported(tmp_path_factory: pytest.TempPathFactory, cornell_root: Path) -> tuple[Path, Path]:
    """A dense EfficientNet-Lite0 with a 3-category class map at 64 px (ImageNet encoder, fresh decoder), exported."""
    import torch

    from training.models import ModelConfig, build_model, save_checkpoint

    torch.manual_seed(0)
    cfg = ModelConfig(head="dense", num_classes=3, input_size=64, head_channels=16, pretrained=True)
    model = build_model(cfg)
    with torch.no_grad():  # an untrained decoder's maps are nearly flat: give them the contrast of a trained one
        model.head.out.weight.mul_(30.0)
        model.head.out.bias.zero_()
    root = tmp_path_factory.mktemp("dense")
    ckpt = root / "dense.pt"
    save_checkpoint(
        ckpt,
        {
            "model": model.state_dict(),
            "config": cfg.to_dict(),
            "preprocess": cfg.preprocess_spec().to_dict(),
            "categories": ["a", "b", "c"],
            "epoch": 1,
            "data": {"datasets": [f"cornell:{cornell_root}"]},
        },
    )
    out = root / "dense.onnx"
    exporter.export_checkpoint(ckpt, out, parity_images=8, log=lambda *_: None)
    return ckpt, out


def test_dense_export_has_dynamic_height_and_width_and_a_class_map(
    dense_exported: tuple[Path, Path], cornell_root: Path
) -> None:
    from export.images import frame_inputs
    from training.models import load_checkpoint

    ckpt, out = dense_exported
    card = load_card(out)
    assert card.regions is True and card.head == "dense"
    assert (card.onnx.class_output, card.onnx.class_map_output) == ("class_logits", "class_map")
    frames = card.parity["fp32_vs_torch_frames"]
    assert frames["ok"] and (frames["height"], frames["width"], frames["images"]) == (96, 128, 8)
    (inp,) = onnx.load(str(out)).graph.input
    assert all(d.dim_param for d in inp.type.tensor_type.shape.dim[2:])
    assert [o.name for o in onnx.load(str(out)).graph.output] == ["grasp", "class_logits", "class_map"]
    model, _ = load_checkpoint(ckpt)
    sess = make_session(out)
    records = find_records(cornell_root)
    # The default crop, a whole frame at that scale, and a region whose sides are no multiple of 32.
    for h, w in ((64, 64), (96, 128), (72, 100)):
        x = frame_inputs(records, card.spec(), h, w, limit=3)
        ref = torch_outputs(model, x)
        got = run_batched(sess, x)
        assert got["grasp"].shape == (3, 5, h // 4, w // 4) and got["class_map"].shape == (3, 3, h // 4, w // 4)
        assert fp32_parity(got, ref)["ok"], (h, w)
        assert ref["grasp"][:, 0].std() > 1e-2  # not a flat map


def test_non_dense_exports_keep_a_fixed_size(exported: Path) -> None:
    card = load_card(exported)
    assert card.regions is False and card.onnx.class_map_output is None


def test_int8_quantises_the_dynamic_dense_model(
    dense_exported: tuple[Path, Path], cornell_root: Path, tmp_path: Path
) -> None:
    from export.images import frame_inputs
    from export.quantize import quantize_int8

    _, out = dense_exported
    spec = load_card(out).spec()
    records = find_records(cornell_root)
    q = quantize_int8(out, tmp_path / "int8.onnx", network_inputs(records, spec, limit=8))
    assert {"QuantizeLinear", "DequantizeLinear"} <= {n.op_type for n in onnx.load(str(q)).graph.node}
    f_sess, q_sess = make_session(out), make_session(q)
    for h, w in ((64, 64), (96, 128)):
        x = frame_inputs(records, spec, h, w, limit=4)
        f, g = run_batched(f_sess, x), run_batched(q_sess, x)
        assert g["grasp"].shape == f["grasp"].shape == (4, 5, h // 4, w // 4)
        assert g["class_map"].shape == f["class_map"].shape
        # Quantised, not broken: its quality map follows fp32's.
        corr = np.corrcoef(f["grasp"][:, 0].ravel(), g["grasp"][:, 0].ravel())[0, 1]
        assert corr > 0.9, (h, w, corr)
