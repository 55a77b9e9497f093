"""int8 cross-validation on a real (tiny) fine-tuned grasp-cv run: calibration never sees a test fold."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from export.int8_cv import INT8_MAX_LOSS, fold_records, run_records
from export.int8_cv import get_args_parser as int8_parser
from export.int8_cv import main as int8_main
from service.card import load_card
from training.cv import get_args_parser as cv_parser
from training.cv import main as cv_main
from training.models import read_checkpoint


@pytest.fixture(scope="module")
def finetuned_cv(cornell_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cv")
    synth = out / "synth"
    from training.data.synthetic import generate

    generate(synth, n=2, seed=3, progress=False)
    cv_main(cv_parser().parse_args(tiny_cv_argv(cornell_root, synth, out / "run")))
    return out / "run"


def tiny_cv_argv(cornell_root: Path, synth: Path, out: Path) -> list[str]:
    return ["--data", f"cornell:{cornell_root}", "--extra", f"cornell:{synth}", "--mode", "finetune",
            "--models", "alexnet/direct", "--alexnet-width", "0.25", "--fc-sizes", "32", "32", "--input-size", "64",
            "--split", "object", "--folds", "2", "--epochs", "1", "--views", "1", "--batch-size", "16",
            "--depth-dropout", "0.5", "--soup", "2", "--freeze-blocks", "0", "--out", str(out),
            "--no-progress"]  # fmt: skip


def test_a_rerun_that_only_scores_the_folds_keeps_their_training_time(finetuned_cv: Path, cornell_root: Path) -> None:
    def fold_seconds(report: dict) -> list[float]:
        return [f["train_seconds"] for f in report["results"]["alexnet/direct"]["object"]["folds"]]

    first = json.loads((finetuned_cv / "cv.json").read_text())
    for f, seconds in enumerate(fold_seconds(first)):  # both soup members' epochs
        members = sorted((finetuned_cv / "alexnet_direct" / "object" / f"fold{f}").glob("seed*/metrics.jsonl"))
        assert len(members) == 2
        assert seconds == pytest.approx(sum(json.loads(m.read_text())["seconds"] for m in members)) and seconds > 0
    again = cv_main(cv_parser().parse_args(tiny_cv_argv(cornell_root, finetuned_cv.parent / "synth", finetuned_cv)))
    assert fold_seconds(again) == fold_seconds(first)  # trained before: scored, not retrained, same cost
    assert again["results"]["alexnet/direct"]["object"]["train_seconds"] == pytest.approx(sum(fold_seconds(first)))


def test_int8_cv_scores_every_fold_with_training_only_calibration(finetuned_cv: Path) -> None:
    saved = json.loads((finetuned_cv / "cv.json").read_text())
    folds = saved["results"]["alexnet/direct"]["object"]["folds"]
    # --soup 2: each fold's tested model is the weight average of two fine-tunings with their own seeds.
    soup = read_checkpoint(finetuned_cv / "alexnet_direct" / "object" / "fold0" / "last.pt")["soup"]
    assert soup["seeds"] == [0, 1] and all(Path(m).is_file() for m in soup["members"])
    data, extra = run_records(saved)
    for fold in folds:
        train, test = fold_records(data, extra, fold)
        # The fold's own test images are never calibration candidates; the extra images always are.
        # (by file: the synthetic extra images reuse Cornell's image ids)
        assert not {r.rgb_path for r in train} & {r.rgb_path for r in test}
        assert sorted(r.image_id for r in test) == sorted(fold["test_ids"])
        assert len(train) + len(test) == 68 + 2
        assert sum(Path(r.rgb_path).is_relative_to(finetuned_cv.parent / "synth") for r in train) == 2

    report = int8_main(int8_parser().parse_args(["--cv", str(finetuned_cv), "--calib-images", "8"]))
    assert json.loads((finetuned_cv / "int8_cv.json").read_text()) == report
    s = report["object"]
    assert [f["fold"] for f in s["folds"]] == [0, 1]
    for key in ("fp32", "int8", "fp32_no_depth", "int8_no_depth"):  # the card says depth is optional
        assert s[key]["images"] == 68
        assert s[key]["correct"] == sum(sum(f[key]["correct_per_image"]) for f in s["folds"])
    assert s["int8_loss"] == pytest.approx(s["fp32"]["grasp_accuracy"] - s["int8"]["grasp_accuracy"])
    assert s["int8_within_bound"] == (max(s["int8_loss"], s["int8_loss_no_depth"]) <= INT8_MAX_LOSS)
    assert all(f["calibration_images"] == 8 for f in s["folds"])  # 4 images, each with and without depth
    fold_dir = finetuned_cv / "alexnet_direct" / "object" / "fold0" / "onnx"
    assert load_card(fold_dir / "int8.onnx").onnx.precision == "int8"
    assert load_card(fold_dir / "fp32.onnx").onnx.precision == "fp32"


def test_auto_precision_bundles_int8_only_within_a_point() -> None:
    from export.default_model import choose_precision

    def report(loss: float, loss_no_depth: float) -> dict[str, object]:
        worst = max(loss, loss_no_depth)
        return {"object": {"int8_loss": loss, "int8_loss_no_depth": loss_no_depth, "int8_within_bound": worst <= 0.01}}

    assert choose_precision(report(0.0, 0.01), int8_exported=True) == "int8"
    assert choose_precision(report(0.0, 0.015), int8_exported=True) == "fp32"
    assert choose_precision(report(-0.02, 0.0), int8_exported=False) == "fp32"  # the int8 export failed its check
    assert choose_precision(None, int8_exported=True) == "fp32"  # never cross-validated


def test_int8_cv_of_a_joint_run_scores_each_set_on_its_own_folds(
    cornell_root: Path, crops_root: Path, tmp_path: Path
) -> None:
    # The joint protocol (make default-model's mixed recipe): one model per fold, tested on every set's fold.
    run = tmp_path / "joint"
    argv = ["--protocol", "joint", "--data", f"crops[10]:{crops_root}", f"cornell[10]:{cornell_root}",
            "--models", "dense+cls", "--mode", "finetune", "--joint-mix", "0.5", "--folds", "2", "--views", "1",
            "--epochs", "1", "--batch-size", "4", "--input-size", "64", "--head-channels", "16",
            "--out", str(run), "--no-progress"]  # fmt: skip
    cv_main(cv_parser().parse_args(argv))
    report = int8_main(int8_parser().parse_args(["--cv", str(run), "--calib-images", "4"]))
    crops, cornell = report["sets"]["crops[10]"], report["sets"]["cornell[10]"]
    assert set(crops) >= {"fp32_no_depth", "int8_no_depth"} and "fp32" not in crops  # RGB only: no depth to send
    assert crops["fp32_no_depth"]["images"] == 10 and cornell["fp32"]["images"] == cornell["int8_no_depth"]["images"]
    assert cornell["fp32"]["images"] == 10
    losses = [v for s in report["sets"].values() for k, v in s.items() if k.startswith("int8_loss")]
    assert len(losses) == 3 and report["object"]["int8_within_bound"] == (max(losses) <= INT8_MAX_LOSS)
    assert report["object"]["fp32"] == cornell["fp32"]  # what make default-model's --precision auto reads
