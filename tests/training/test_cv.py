"""grasp-cv on the real Cornell images: folds test every image once, only Cornell is tested, tables are written."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from training.config import TrainConfig
from training.cv import get_args_parser, main
from training.cv_config import CVConfig, ModelKind
from training.cv_report import PAPER, markdown_table, merge_reports
from training.data.sources import parse_source


def test_model_kinds_parse_and_list_the_valid_ones() -> None:
    assert ModelKind.parse("multigrasp", "efficientnet_lite0") == ModelKind("efficientnet_lite0", "multigrasp", False)
    assert ModelKind.parse("alexnet/direct+cls", "efficientnet_lite0") == ModelKind("alexnet", "direct", True)
    with pytest.raises(ValueError, match="direct, direct\\+cls, multigrasp"):
        ModelKind.parse("yolo", "alexnet")
    with pytest.raises(ValueError, match="valid backbones: alexnet, efficientnet_lite0"):
        ModelKind.parse("vgg/direct", "alexnet")
    with pytest.raises(ValueError, match="cached, finetune"):
        CVConfig(mode="fast")


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--depth-dropout", "1.5"], "depth_dropout is a probability"),
        (["--depth-cutout", "-0.1"], "depth_cutout is a probability"),
        (["--soup", "0"], "soup is a number of fine-tunings"),
        (["--epochs", "0"], "epochs, batch_size and views"),
        (["--mode", "finetune", "--models", "alexnet/direct"], "freezes efficientnet blocks; alexnet/direct has none"),
    ],
)
def test_bad_training_settings_stop_before_any_fold(flags: list[str], message: str, tmp_path: Path) -> None:
    # Checked when the config is built, before the data loads (there is none here): a run would otherwise
    # find them at its first fine-tuning.
    args = get_args_parser().parse_args(["--data", f"cornell:{tmp_path / 'none'}", "--out", str(tmp_path), *flags])
    with pytest.raises(ValueError, match=message):
        main(args)
    assert not any(tmp_path.iterdir())
    with pytest.raises(ValueError, match="valid precisions: fp32, bf16"):
        CVConfig(train=TrainConfig(precision="fp8"))


def test_cached_cv_on_cornell_with_training_only_extra_data(cornell_root: Path, tmp_path: Path) -> None:
    synth = tmp_path / "synth"
    from training.data.synthetic import generate

    generate(synth, n=3, seed=1, progress=False)
    out = tmp_path / "cv"
    args = get_args_parser().parse_args(
        ["--data", f"cornell:{cornell_root}", "--extra", f"cornell:{synth}", "--models", "direct+cls", "multigrasp",
         "--split", "image", "object", "--folds", "5", "--views", "1", "--extra-views", "1", "--epochs", "2",
         "--input-size", "64", "--grid", "2", "--head-channels", "16", "--head-fc", "32", "--out", str(out),
         "--no-progress"]
    )  # fmt: skip
    report = main(args)
    saved = json.loads((out / "cv.json").read_text())
    assert saved["test_images"] == 68 and saved["extra_train_images"] == 3
    for name in ("efficientnet_lite0/direct+cls", "efficientnet_lite0/multigrasp"):
        r = saved["results"][name]
        assert r["ms_per_image"] > 0
        for split in ("image", "object"):
            folds = r[split]["folds"]
            assert len(folds) == 5
            # Every Cornell image is tested exactly once; the synthetic images only ever train.
            assert sum(f["test_images"] for f in folds) == 68
            assert all(f["train_images"] + f["test_images"] == 68 + 3 for f in folds)
            ids = [i for f in folds for i in f["test_ids"]]
            assert sorted(ids) == sorted(r.image_id for r in parse_source(f"cornell:{cornell_root}"))
            per_image = [c for f in folds for c in f["correct_per_image"]]
            assert len(per_image) == 68
            # The reported accuracy is the count of images whose top grasp passed, fold by fold and overall.
            for f in folds:
                assert f["correct"] == sum(f["correct_per_image"]) and len(f["correct_per_image"]) == f["test_images"]
            assert r[split]["grasp_accuracy"] == pytest.approx(sum(per_image) / 68)
            # Bootstrap intervals over objects beside each mean, overall and per fold.
            lo, hi = r[split]["grasp_accuracy_ci95"]
            assert lo <= r[split]["grasp_accuracy"] <= hi
            assert all(f["grasp_accuracy_ci95"][0] <= f["grasp_accuracy"] <= f["grasp_accuracy_ci95"][1] for f in folds)
    cls_folds = saved["results"]["efficientnet_lite0/direct+cls"]["image"]["folds"]
    cls = saved["results"]["efficientnet_lite0/direct+cls"]["image"]["class_accuracy"]
    assert cls == pytest.approx(sum(f["class_correct"] for f in cls_folds) / 68)
    assert saved["results"]["efficientnet_lite0/multigrasp"]["image"]["class_accuracy"] is None
    table = (out / "cv.md").read_text()
    assert table == markdown_table(report)
    assert "| MultiGrasp (efficientnet_lite0) |" in table and f"{100 * PAPER['multigrasp']['image']:.1f}%" in table
    # Splits run separately merge into the same table.
    halves = []
    for split in ("image", "object"):
        half = json.loads(json.dumps(saved))
        for r in half["results"].values():
            r.pop("object" if split == "image" else "image")
        halves.append(half)
    assert markdown_table(merge_reports(halves)) == table


def test_object_split_keeps_objects_together(cornell_root: Path) -> None:
    from training.data.sources import parse_source
    from training.data.splits import kfold

    records = parse_source(f"cornell:{cornell_root}")
    for train, test in kfold(records, 5, "object", 0):
        assert not {records[i].object_id for i in train} & {records[i].object_id for i in test}


def test_feature_cache_round_trip_and_selection(tmp_path: Path) -> None:
    import numpy as np
    import torch

    from training.features import FeatureCache

    c = FeatureCache(
        torch.randn(6, 4, 2, 2).half(),
        [np.full((i % 3, 4, 2), float(i)) for i in range(6)],
        torch.tensor([0, 1, -1, 0, 1, -1]),
        np.arange(6) % 3,
    )
    c.save(tmp_path / "f.pt")
    d = FeatureCache.load(tmp_path / "f.pt")
    assert torch.equal(c.feats, d.feats) and torch.equal(c.labels, d.labels)
    assert all(np.array_equal(a, b) for a, b in zip(c.corners, d.corners, strict=True))
    s = d.select([1])
    assert s.owner.tolist() == [1, 1] and [float(x[0, 0, 0]) for x in s.corners] == [1.0, 4.0]


def test_joint_protocol_trains_once_per_fold_and_tests_both_cvs(
    cornell_root: Path, crops_root: Path, tmp_path: Path
) -> None:
    from training.data.categories import CATEGORIES

    out = tmp_path / "joint"
    args = get_args_parser().parse_args(
        ["--protocol", "joint", "--data", f"crops[40]:{crops_root}", f"cornell:{cornell_root}",
         "--models", "dense+cls", "--mode", "cached", "--views", "1", "--crops-views", "1", "--epochs", "1",
         "--input-size", "64", "--head-channels", "16", "--variants", "3", "--out", str(out), "--no-progress"]
    )  # fmt: skip
    report = main(args, command="grasp-cv --protocol joint (test)")
    saved = json.loads((out / "cv.json").read_text())
    assert saved["variants"] == 3 and saved["protocol"] == "joint" and saved["categories"] == list(CATEGORIES)
    assert {"command", "note", "date", "commit"} <= set(saved)
    crops, cornell = saved["results"]["crops[40]"], saved["results"]["cornell"]
    assert crops["split"] == "blocks" and set(crops) == {"split", "rgb"}  # RGB-only set: one condition
    assert cornell["split"] == "object" and {"rgbd", "rgb"} <= set(cornell)
    for res, n in ((crops["rgb"], 40), (cornell["rgbd"], 68), (cornell["rgb"], 68)):
        folds = res["folds"]
        assert len(folds) == 5 and sum(f["test_images"] for f in folds) == res["images"] == n
        # One training per fold: the same training side for every test set of that fold.
        assert [f["train_images"] for f in folds] == [f["train_images"] for f in crops["rgb"]["folds"]]
        seen: dict[str, int] = {}
        for k, f in enumerate(folds):
            assert all(seen.setdefault(o, k) == k for o in f["test_objects"])  # no object in two folds
        for key in ("grasp_accuracy", "class_accuracy", "majority_class_accuracy"):
            lo, hi = res[f"{key}_ci95"]
            assert 0 <= lo <= res[key] <= hi <= 1
        assert all(len(f["class_correct_per_image"]) == f["test_images"] for f in folds)
        assert res["class_accuracy"] == pytest.approx(np.mean([c for f in folds for c in f["class_correct_per_image"]]))
    # Every fold trains on the other folds of both sets: 40 + 68 images less the fold's own tests.
    for k in range(5):
        tested = crops["rgb"]["folds"][k]["test_images"] + cornell["rgbd"]["folds"][k]["test_images"]
        assert crops["rgb"]["folds"][k]["train_images"] == 40 + 68 - tested
    table = (out / "cv.md").read_text()
    assert "chosen from 3 variant(s)" in table and "| cornell (RGB-D) | object | 68 | 20 |" in table
    r = cornell["rgbd"]
    assert f"{100 * r['grasp_accuracy']:.1f} % [{100 * r['grasp_accuracy_ci95'][0]:.1f}," in table
    assert report["results"] == saved["results"]


def test_joint_mix_draws_the_rgb_only_folds_into_every_batch(
    cornell_root: Path, crops_root: Path, tmp_path: Path
) -> None:
    # --joint-mix: the crops' training folds are the mix source of every fold's fine-tuning (not pooled), the
    # RGB-D folds the main one; a dense class map is read at the top grasp and pooled over the grasp region.
    # --joint-pretrain-epochs / --joint-warmup-synthetic: each fold first pretrains on its own RGB-only folds.
    from training.models import read_checkpoint

    out = tmp_path / "mixed"
    args = get_args_parser().parse_args(
        ["--protocol", "joint", "--data", f"crops[20]:{crops_root}", f"cornell[10]:{cornell_root}",
         "--models", "dense+cls", "--mode", "finetune", "--joint-mix", "0.5", "--folds", "2", "--views", "1",
         "--epochs", "1", "--batch-size", "4", "--input-size", "64", "--head-channels", "16", "--out", str(out),
         "--joint-pretrain-epochs", "1", "--joint-warmup-synthetic", "2", "--joint-warmup-crops", "3",
         "--no-progress"]
    )  # fmt: skip
    report = main(args, command="grasp-cv --protocol joint --joint-mix 0.5 (test)")
    assert report["mix_fraction"] == 0.5 and report["stages"]["pretrain_epochs"] == 1
    crops, cornell = report["results"]["crops[20]"], report["results"]["cornell[10]"]
    for k in range(2):
        fold = out / "efficientnet_lite0_dense+cls" / "joint" / f"fold{k}"
        final = read_checkpoint(fold / "last.pt")
        crops_train = 20 - crops["rgb"]["folds"][k]["test_images"]
        assert final["data"]["mix_images"] == crops_train
        assert final["data"]["train_images"] == 10 - cornell["rgbd"]["folds"][k]["test_images"]
        # The stages before it: the fold's crops alone, then 2 synthetic scenes beside 3 of those crops.
        assert final["train"]["init"] == str(fold / "warmup" / "last.pt")
        assert read_checkpoint(fold / "pretrain" / "last.pt")["data"]["train_images"] == crops_train
        warm = read_checkpoint(fold / "warmup" / "last.pt")
        assert warm["data"]["train_images"] == 2 + 3 and warm["train"]["init"] == str(fold / "pretrain" / "last.pt")
    for res in (crops["rgb"], cornell["rgbd"]):
        lo, hi = res["pooled_class_accuracy_ci95"]
        assert 0 <= lo <= res["pooled_class_accuracy"] <= hi <= 1
        pooled = [c for f in res["folds"] for c in f["pooled_class_correct_per_image"]]
        assert res["pooled_class_accuracy"] == pytest.approx(np.mean(pooled))
    assert "Category (pooled)" in (out / "cv.md").read_text()


def test_pooled_category_weights_the_class_map_by_grasp_quality() -> None:
    from training.evaluation import pooled_category

    cmap = np.zeros((1, 3, 4, 4), np.float32)
    cmap[0, 1, :, :2] = 5.0  # category 1 on the left half
    cmap[0, 2, :, 2:] = 5.0  # category 2 on the right half
    grasp = np.zeros((1, 5, 4, 4), np.float32)
    grasp[0, 0, :, 2:] = 0.9  # the grasps are on the right half
    assert pooled_category({"class_map": cmap, "grasp": grasp}, 0) == 2
    grasp[0, 0] = 0.0
    grasp[0, 0, 0, 0] = 1.0
    assert pooled_category({"class_map": cmap, "grasp": grasp}, 0) == 1
    assert pooled_category({"grasp": grasp}, 0) is None  # no class map, nothing to pool


def test_top_category_reads_the_class_map_at_the_top_grasp_else_the_logits() -> None:
    from training.evaluation import top_category

    cmap = np.zeros((1, 3, 4, 4), np.float32)
    cmap[0, 2, 3, 0] = 5.0  # category 2 at map row 3, column 0
    cmap[0, 1] = 1.0  # category 1 everywhere else: the pooled winner
    out = {"class_map": cmap, "class_logits": np.array([[9.0, 0.0, 0.0]], np.float32)}
    grasp_at = np.array([2.0, 14.0, 0.0, 4.0, 4.0])  # input px (x=2, y=14) of a 16 px input -> map (row 3, col 0)
    assert top_category(out, 0, grasp_at, 16) == 2
    assert top_category(out, 0, None, 16) == 1  # no grasp: pooled over the image
    assert top_category({"class_logits": out["class_logits"]}, 0, grasp_at, 16) == 0
    assert top_category({}, 0, grasp_at, 16) is None
