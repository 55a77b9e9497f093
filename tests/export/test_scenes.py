"""grasp-scenes: the development scene sets built from the real data, their labels, folds and scoring."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from export.images import find_records
from export.scenes import cli
from export.scenes_build import BuildConfig, build, extend_columns
from export.scenes_score import SceneFrame, bootstrap, in_fold, load_scenes, score
from service.geometry import corners_to_params
from service.preprocess import PreprocessSpec, center_crop_box
from service.region_readout import Readout
from testsupport.tiny_model import make_model, make_region_model
from training.data.crops import find_crops
from training.data.records import read_cornell_rectangles
from training.data.splits import kfold

FRAMES = 4


@pytest.fixture(scope="module")
def sets(cornell_root: Path, crops_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("scenes")
    build(BuildConfig(out=str(out), cornell=str(cornell_root), crops=str(crops_root), limit=FRAMES))
    return out


def _rgb(path: Path) -> np.ndarray:
    return cv2.imread(str(path), cv2.IMREAD_COLOR)[:, :, ::-1]


def _centres(corners: np.ndarray) -> np.ndarray:
    return np.floor(corners.mean(axis=1)).astype(int)  # floor: exact under an integer shift


def test_offcentre_labels_moved_with_the_pixels_and_depth(sets: Path) -> None:
    manifest, frames = load_scenes(sets / "offcentre")
    assert len(frames) == FRAMES and manifest["canvas"] == [1280, 480]
    for frame, meta in zip(frames, manifest["frames"], strict=True):
        (obj,) = frame.objects
        ox, oy = meta["objects"][0]["offset"]
        src_rgb = _rgb(obj.source_image)
        src_pos = read_cornell_rectangles(obj.source_image.with_name(obj.source_image.name[:-5] + "cpos.txt"))[0]
        out_rgb = _rgb(frame.image)
        assert out_rgb.shape == (480, 1280, 3)
        assert frame.depth is not None
        src_d = cv2.imread(str(obj.source_image.with_name(obj.source_image.name[:-5] + "d.tiff")), cv2.IMREAD_UNCHANGED)
        out_d = cv2.imread(str(frame.depth), cv2.IMREAD_UNCHANGED)
        np.testing.assert_allclose(obj.grasps, src_pos + np.array([ox, oy]), atol=1e-3)
        for (x, y), (u, v) in zip(_centres(src_pos), _centres(obj.grasps), strict=True):
            assert (out_rgb[v, u] == src_rgb[y, x]).all()
            assert out_d[v, u] == src_d[y, x]
        # the depth beyond the frame carries on the table's: no step far off the frame's own range
        lo, hi = np.percentile(src_d[src_d > 0], [1, 99])
        assert lo - 0.2 < float(np.median(out_d[out_d > 0])) < hi + 0.2


def test_offcentre_objects_lie_outside_the_default_crop(sets: Path) -> None:
    crop = center_crop_box(480, 1280, PreprocessSpec())
    for frame in load_scenes(sets / "offcentre")[1]:
        neg = read_cornell_rectangles(frame.image.with_name(frame.image.name[:-5] + "cneg.txt"))[0]
        pts = np.concatenate([frame.objects[0].grasps, neg]).reshape(-1, 2)
        inside_x = (pts[:, 0] >= crop.x0 - 0.5) & (pts[:, 0] <= crop.x0 + crop.side - 0.5)
        inside_y = (pts[:, 1] >= crop.y0 - 0.5) & (pts[:, 1] <= crop.y0 + crop.side - 0.5)
        assert not (inside_x & inside_y).any(), frame.image.name
        # all on one side of the crop: the object as a whole is outside it
        assert (pts[:, 0] < crop.x0).all() or (pts[:, 0] >= crop.x0 + crop.side).all()


def test_offcentre_is_a_cornell_layout_grasp_eval_reads(sets: Path, cornell_root: Path) -> None:
    records = find_records(sets / "offcentre")
    source = {r.image_id: r for r in find_records(cornell_root)}
    assert len(records) == FRAMES
    for r in records:
        assert r.depth_path is not None and r.neg_path is not None
        assert (r.object_id, r.category) == (source[r.image_id].object_id, source[r.image_id].category)


def test_pairs_hold_two_different_objects_with_their_labels(sets: Path) -> None:
    manifest, frames = load_scenes(sets / "pairs")
    assert len(frames) == FRAMES and manifest["canvas"] == [448, 336]
    for frame, meta in zip(frames, manifest["frames"], strict=True):
        assert frame.depth is None and len(frame.objects) == 2
        a, b = frame.objects
        assert a.object_id != b.object_id and a.fold == b.fold
        assert a.category and b.category
        out = _rgb(frame.image)
        assert out.shape == (336, 448, 3)
        for obj, o_meta in zip(frame.objects, meta["objects"], strict=True):
            ox, oy = o_meta["offset"]
            src = _rgb(obj.source_image)
            src_pos = read_cornell_rectangles(obj.source_image.with_name(obj.source_image.name[:-5] + "cpos.txt"))[0]
            np.testing.assert_allclose(obj.grasps, src_pos + np.array([ox, oy]), atol=1e-3)
            for (x, y), (u, v) in zip(_centres(src_pos), _centres(obj.grasps), strict=True):
                if 0 <= x < src.shape[1] and 0 <= y < src.shape[0]:
                    assert (out[v, u] == src[y, x]).all()


def test_build_is_deterministic_for_a_seed(cornell_root: Path, crops_root: Path, tmp_path: Path) -> None:
    def once(out: Path, seed: int) -> list[dict[str, object]]:
        build(BuildConfig(str(out), str(cornell_root), str(crops_root), seed=seed, limit=2))
        return [json.loads((out / k / "scenes.json").read_text())["frames"] for k in ("offcentre", "pairs")]

    first, again, other = once(tmp_path / "a", 0), once(tmp_path / "b", 0), once(tmp_path / "c", 1)
    assert first == again and first != other
    img = "offcentre/01/pcd0100r.png"
    assert (tmp_path / "a" / img).read_bytes() == (tmp_path / "b" / img).read_bytes()


def test_folds_partition_the_objects(sets: Path, crops_root: Path) -> None:
    # The pairs' crops folds are grasp-cv's --split blocks folds of the whole source, object by object.
    recs = find_crops(crops_root)
    fold_of = {recs[i].object_id: f for f, (_, test) in enumerate(kfold(recs, 5, "blocks")) for i in test}
    manifest, frames = load_scenes(sets / "pairs")
    assert manifest["fold_rule"] == "training.data.splits.object_blocks(cornell-crops, 5)"
    objs = [o for fr in manifest["frames"] for o in fr["objects"]]
    assert objs and all(o["fold"] == fold_of[o["object_id"]] for o in objs)
    assert sum(len(in_fold(frames, f)) for f in range(5)) == len(frames)


def test_extend_columns_mirrors_the_band_and_leaves_the_input() -> None:
    img = np.arange(2 * 6, dtype=np.float32).reshape(2, 6)
    before = img.copy()
    out = extend_columns(img, 3, 2, ((1, 3), (4, 6)))
    np.testing.assert_array_equal(img, before)
    np.testing.assert_array_equal(out[:, 3:9], img)
    np.testing.assert_array_equal(out[:, :3], img[:, [2, 2, 1]])  # band [1, 3) mirrored, repeated: ..2 2 1 | 1 2
    np.testing.assert_array_equal(out[:, 9:], img[:, [5, 4]])


def _answer(shift: float) -> object:
    """A fake detector: each object's first ground-truth rectangle, moved by ``shift`` pixels, named by its
    object's category."""

    def detect(frame: SceneFrame) -> Readout:
        params = np.stack([corners_to_params(o.grasps[:1])[0] for o in frame.objects])
        params[:, 0] += shift
        cats = [(o.category or "", 1.0) for o in frame.objects]
        return Readout(params, np.linspace(1, 0.5, len(params)), [], cats)

    return detect


@pytest.mark.parametrize("kind", ["offcentre", "pairs"])
def test_scoring_the_ground_truth_is_100_and_a_shifted_answer_0(sets: Path, kind: str) -> None:
    _, frames = load_scenes(sets / kind)
    labels = sorted({o.category for f in frames for o in f.objects if o.category})
    right = score(frames, _answer(0.0), labels, True, n_boot=200)["metrics"]  # type: ignore[arg-type]
    assert right["top_grasp_accuracy"]["value"] == 1.0
    assert right["objects_found"]["value"] == 1.0 and right["objects_found"]["n"] == sum(len(f.objects) for f in frames)
    assert right["grasp_category_accuracy"]["value"] == 1.0
    assert right["objects_found"]["ci95"] == [1.0, 1.0]
    wrong = score(frames, _answer(150.0), labels, True, n_boot=200)["metrics"]  # type: ignore[arg-type]
    assert wrong["top_grasp_accuracy"]["value"] == 0.0 and wrong["objects_found"]["value"] == 0.0
    assert wrong["grasp_category_accuracy"]["n"] == 0  # no correct grasp names anything


def test_bootstrap_resamples_objects() -> None:
    lo, hi = bootstrap([1, 1, 0, 0, 1, 0], [1] * 6, ["a", "a", "b", "b", "c", "d"], n=500)  # type: ignore[misc]
    assert 0.0 <= lo < 0.5 < hi <= 1.0
    assert bootstrap([], [], []) is None


def test_score_command_through_the_runtime(sets: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model = make_region_model(tmp_path / "m")
    out = tmp_path / "pairs.json"
    with pytest.raises(SystemExit) as done:
        cli(["score", str(sets / "pairs"), "--model", str(model), "--json", str(out), "--no-progress", "--fold", "0"])
    assert done.value.code == 0
    report = json.loads(out.read_text())
    assert {"command", "note", "date", "commit"} <= set(report)
    assert report["kind"] == "pairs" and report["roi"] == "full" and report["fold"] == 0
    assert report["frames"] == len(in_fold(load_scenes(sets / "pairs")[1], 0))
    assert report["seen_in_training"] is None  # the tiny model's card names no training data
    assert 0.0 <= report["metrics"]["objects_found"]["value"] <= 1.0
    assert "objects found in top 5" in capsys.readouterr().out


def test_score_refuses_roi_full_on_a_crop_only_model(
    sets: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    crop_only = make_model(tmp_path / "crop-only", head="dense", depth="optional")  # its card: regions false
    with pytest.raises(SystemExit) as done:
        cli(["score", str(sets / "offcentre"), "--model", str(crop_only), "--no-progress"])
    assert done.value.code == 1
    assert '"regions": false' in capsys.readouterr().err


def test_fold_models_score_every_fold_by_its_own_model(
    sets: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # A cross-validation's fold models: fold k's model sees only fold k's frames; the metrics pool every fold.
    models = [str(make_region_model(tmp_path / f"fold{k}")) for k in range(5)]
    out = tmp_path / "offcentre.json"
    argv = ["score", str(sets / "offcentre"), "--fold-models", *models, "--json", str(out), "--no-progress"]
    with pytest.raises(SystemExit) as done:
        cli(argv)
    assert done.value.code == 0
    report = json.loads(out.read_text())
    frames = load_scenes(sets / "offcentre")[1]
    assert report["frames"] == sum(len(in_fold(frames, k)) for k in range(5)) == len(frames)
    assert len(report["fold_models"]) == 5 and "each of 5 folds by its own model" in report["note"]
    lo, hi = report["metrics"]["top_grasp_accuracy"]["ci95"]
    assert 0.0 <= lo <= report["metrics"]["top_grasp_accuracy"]["value"] <= hi <= 1.0
    with pytest.raises(SystemExit) as done:
        cli(["score", str(sets / "offcentre"), "--fold-models", *models[:4], "--no-progress"])
    assert done.value.code == 1
    assert "one model per fold of the set (5), got 4" in capsys.readouterr().err
