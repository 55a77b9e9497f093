"""grasp-eval with the bundled default model on the real images, through the service's runtime and preprocessing."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from export import eval as grasp_eval
from export.images import read_positives
from service.geometry import corners_to_params, is_correct
from service.settings import DEFAULT_MODEL
from testsupport.tiny_model import make_model
from training.data.sources import discover

KEYS = {"images", "grasp_accuracy", "class_accuracy", "ms_per_image"}


def constant_grasp_accuracy(root: Path) -> float:
    """Accuracy of the best fixed guess: a median-sized grasp at the image centre, best of four angles."""
    recs = discover(root)
    gts = [read_positives(r) for r in recs]
    params = np.concatenate([corners_to_params(g) for g in gts])
    h, w = np.median(params[:, 3]), np.median(params[:, 4])
    best = 0.0
    for theta in np.deg2rad([0.0, 45.0, 90.0, -45.0]):
        hits = []
        for r, g in zip(recs, gts, strict=True):
            rows, cols = cv2.imread(str(r.rgb_path)).shape[:2]
            hits.append(is_correct(np.array([cols / 2, rows / 2, theta, h, w]), g))
        best = max(best, float(np.mean(hits)))
    return best


def run_eval(data: Path | str, out: Path, model: str = "default", *extra: str) -> tuple[int, dict]:
    args = grasp_eval.get_args_parser().parse_args(
        ["--model", model, "--data", str(data), "--json", str(out), "--no-progress", *extra]
    )
    rc = grasp_eval.main(args)
    return rc, json.loads(out.read_text()) if out.exists() else {}


def test_default_model_is_bundled() -> None:
    assert DEFAULT_MODEL.is_file() and DEFAULT_MODEL.with_suffix(".json").is_file()
    assert DEFAULT_MODEL.stat().st_size <= 25 * 1024 * 1024


def test_eval_default_model_on_cornell(cornell_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, r = run_eval(cornell_root, tmp_path / "eval.json")
    assert rc == 0
    assert set(r) >= KEYS
    assert r["images"] == 68 and len(r["per_image"]) == 68
    assert isinstance(r["images"], int)
    assert r["depth_used"] is True
    # Far above what a fixed guess scores (0 % on these images): a broken decoder, crop mapping
    # or channel order would not get there.
    baseline = constant_grasp_accuracy(cornell_root)
    assert 0.6 <= r["grasp_accuracy"] <= 1.0 and r["grasp_accuracy"] >= baseline + 0.4, (r["grasp_accuracy"], baseline)
    assert r["grasp_accuracy"] == pytest.approx(np.mean([p["correct"] for p in r["per_image"]]))
    # 8 categories: chance is 1/8.
    assert r["class_accuracy"] is not None and 0.5 <= r["class_accuracy"] <= 1.0
    assert r["class_images"] == 68
    assert 0 < r["ms_per_image"] < 1000
    out = capsys.readouterr().out
    assert "68 images" in out and "grasp accuracy" in out


def test_eval_on_jacquard_has_no_class_accuracy(jacquard_root: Path, tmp_path: Path) -> None:
    rc, r = run_eval(jacquard_root, tmp_path / "eval.json")
    assert rc == 0 and set(r) >= KEYS
    assert r["images"] == 33
    assert r["class_accuracy"] is None
    assert r["grasp_accuracy"] > constant_grasp_accuracy(jacquard_root)


def test_eval_reports_a_missing_model(cornell_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, r = run_eval(cornell_root, tmp_path / "eval.json", model=str(tmp_path / "nope.onnx"))
    assert rc == 1 and r == {}
    assert "nope.onnx" in capsys.readouterr().err


def test_eval_dense_model_with_and_without_depth(cornell_root: Path, tmp_path: Path) -> None:
    model = make_model(tmp_path, "dense", depth="optional", name="dense")
    rc, with_depth = run_eval(cornell_root, tmp_path / "d.json", str(model))
    assert rc == 0 and set(with_depth) >= KEYS and with_depth["depth_used"] is True
    rc, without = run_eval(cornell_root, tmp_path / "nd.json", str(model), "--no-depth")
    assert rc == 0 and set(without) >= KEYS
    assert without["depth_used"] is False and without["images"] == 68
    # The depth channel was left empty: the grasps differ from the run with depth.
    assert [p["top_grasp"] for p in without["per_image"]] != [p["top_grasp"] for p in with_depth["per_image"]]


def test_eval_no_depth_needs_a_depth_optional_card(
    cornell_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model = make_model(tmp_path, "multigrasp", name="req")
    rc, r = run_eval(cornell_root, tmp_path / "x.json", str(model), "--no-depth")
    assert rc == 1 and r == {}
    err = capsys.readouterr().err
    assert "--no-depth" in err and 'requires depth (its card says "depth": "required")' in err and "req.json" in err


def test_eval_counts_an_image_without_any_grasp_as_a_miss(cornell_root: Path, tmp_path: Path) -> None:
    model = make_model(tmp_path, "dense", name="empty", quality_bias=-40.0, dense={"min_quality": 0.5})
    rc, r = run_eval(cornell_root, tmp_path / "e.json", str(model))
    assert rc == 0 and r["images"] == 68
    assert r["grasp_accuracy"] == 0.0 and r["no_grasp_images"] == 68
    assert all(p["top_grasp"] is None and p["score"] is None and not p["correct"] for p in r["per_image"])


def test_seen_in_training_counts_the_cards_training_images(
    tmp_path: Path, cornell_root: Path, jacquard_root: Path
) -> None:
    from service.card import load_card

    path = make_model(tmp_path, "dense")
    cornell, jacquard = discover(cornell_root), discover(jacquard_root)
    card_json = path.with_suffix(".json")

    def with_training(datasets: list[str] | None, mix: list[str] | None = None) -> int | None:
        card = json.loads(card_json.read_text())
        card["training"] = {} if datasets is None else {"data": {"datasets": datasets, "mix_datasets": mix or []}}
        card_json.write_text(json.dumps(card))
        return grasp_eval.seen_in_training(load_card(path), cornell + jacquard, repo=grasp_eval.REPO)

    # The bundled model's cards name data relative to the repository (../shared/data/...). Lexically: ../shared is
    # often a symbolic link, and a resolved path is then not under the repository's parent at all.
    rel = os.path.relpath(cornell_root, grasp_eval.REPO.parent)
    assert with_training([f"cornell:../{rel}"]) == len(cornell)
    assert with_training([f"cornell:../{rel}", f"jacquard:{jacquard_root.resolve()}"]) == len(cornell) + len(jacquard)
    assert with_training(["synthetic:4:1", f"jacquard:{jacquard_root.resolve()}"]) == len(jacquard)
    # --mix sets are trained on in every batch: seen as much as --data's.
    assert with_training([f"jacquard:{jacquard_root.resolve()}"], [f"cornell:../{rel}"]) == len(cornell) + len(jacquard)
    assert with_training(None) is None  # the card does not say
    assert with_training([]) is None
    assert with_training([f"cornell:{tmp_path / 'not-here'}"]) is None  # not on this machine: unknown, not 0


def test_seen_in_training_through_symbolic_links(tmp_path: Path) -> None:
    """Users keep datasets behind symbolic links: ``../shared`` a link to another disk, the repository itself
    reached through a link. The card's relative paths and the evaluated records still name the same images."""
    from service.card import load_card
    from training.data.sources import synthetic_root

    store = tmp_path / "disk" / "datasets"
    data = synthetic_root(3, seed=5, cache_dir=store / "data")
    work = tmp_path / "work"
    (work / "repo").mkdir(parents=True)
    (work / "shared").symlink_to(store, target_is_directory=True)
    (work / "repo-link").symlink_to(work / "repo", target_is_directory=True)
    linked = work / "shared" / "data" / data.name
    path = make_model(tmp_path, "dense")
    card_json = path.with_suffix(".json")

    def seen(spec: str, records_root: Path, repo: Path) -> int | None:
        card = json.loads(card_json.read_text())
        card["training"] = {"data": {"datasets": [spec]}}
        card_json.write_text(json.dumps(card))
        return grasp_eval.seen_in_training(load_card(path), discover(records_root), repo=repo)

    n = len(discover(data))
    assert n == 3
    rel = f"cornell:../shared/data/{data.name}"
    assert seen(rel, linked, work / "repo") == n  # records named through the link
    assert seen(rel, data, work / "repo") == n  # records named by the link's target
    assert seen(rel, linked, work / "repo-link") == n  # the repository reached through a link
    assert seen(f"cornell:{linked}", data, work / "repo") == n  # an absolute path through the link
    assert seen("cornell:../shared/data/elsewhere", linked, work / "repo") is None  # not on this machine


def test_eval_reads_crops_rgb_only_with_intervals_over_objects(crops_root: Path, tmp_path: Path) -> None:
    # 300 views spread evenly over the 2,228 (a data spec), so that most objects are in.
    rc, r = run_eval(f"crops[300]:{crops_root}", tmp_path / "c.json", "default")
    assert rc == 0 and set(r) >= KEYS | {"grasp_accuracy_ci95", "class_accuracy_ci95"}
    assert r["images"] == 300 and 120 < r["objects"] <= 189 and r["depth_used"] is False
    lo, hi = r["grasp_accuracy_ci95"]
    assert 0 <= lo <= r["grasp_accuracy"] <= hi <= 1 and hi - lo < 0.25
    # The views are already at the serving scale, seen whole: far above the fixed guess (a centre crop of
    # the 224 px view would shrink every grasp by 2/3 and miss the IoU).
    assert r["grasp_accuracy"] >= constant_grasp_accuracy(crops_root) + 0.2
    if r["class_accuracy"] is not None:
        clo, chi = r["class_accuracy_ci95"]
        assert clo <= r["class_accuracy"] <= chi


def test_eval_on_cornell_reports_intervals_over_its_objects(cornell_root: Path, tmp_path: Path) -> None:
    model = make_model(tmp_path, "dense", depth="optional", name="dense")
    rc, r = run_eval(cornell_root, tmp_path / "d.json", str(model))
    assert rc == 0 and r["objects"] == 20
    lo, hi = r["grasp_accuracy_ci95"]
    assert lo <= r["grasp_accuracy"] <= hi
