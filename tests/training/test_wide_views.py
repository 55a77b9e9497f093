"""--view-size: RGB-D training views wider than the model's input, at the serving scale (training/views.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.geometry import corners_to_params
from service.preprocess import PreprocessSpec, center_crop_box
from tests.conftest import CORNELL, CROPS
from training.config import TrainConfig
from training.data.categories import CATEGORIES
from training.data.sources import parse_source
from training.dense_targets import dense_targets
from training.models import read_checkpoint
from training.train import get_args_parser, main
from training.views import GraspViews, collate_sizes, load_samples, wide_spec


def test_a_wide_view_has_the_default_crops_scale_and_too_wide_a_view_is_refused() -> None:
    spec = PreprocessSpec()  # 224 px from 2/3 of the short side
    wide = wide_spec(spec, 320)
    box, wide_box = center_crop_box(480, 640, spec), center_crop_box(480, 640, wide)
    assert wide_box.out_size == 320 and wide_box.side == 457
    assert wide_box.scale == pytest.approx(box.scale, rel=2e-3)
    with pytest.raises(ValueError, match="at most 320 px"):
        wide_spec(spec, 352)
    with pytest.raises(ValueError, match="multiple of 32"):
        TrainConfig(view_size=300)


def test_frames_get_wide_views_and_crops_keep_theirs_one_batch_per_size() -> None:
    records = parse_source(f"cornell[2]:{CORNELL}") + parse_source(f"crops[2]:{CROPS}")
    spec = PreprocessSpec(layout="rgbd", mean=(0.5,) * 4, std=(0.25,) * 4)
    views = GraspViews(load_samples(records), spec, CATEGORIES, True, view_size=320)
    items = [views[i] for i in range(len(views))]
    sides = [x.shape[-1] for x, _, _ in items]
    assert sides == [320, 320, 224, 224]
    for (x, corners, _), side in zip(items, sides, strict=True):
        centres = np.asarray(corners).reshape(-1, 4, 2).mean(axis=1)
        assert x.shape == (4, side, side) and len(centres) and ((centres >= 0) & (centres < side)).all()
    batches = collate_sizes([items[2], items[0], items[3], items[1]])
    assert [tuple(b.x.shape) for b in batches] == [(2, 4, 224, 224), (2, 4, 320, 320)]
    # The test-time views stay the model's own.
    assert GraspViews(load_samples(records[:1]), spec, CATEGORIES, False, view_size=320)[0][0].shape[-1] == 224


def test_dense_sizes_stay_fractions_of_the_model_input_in_a_wider_view() -> None:
    corners = np.array([[[100.0, 100.0], [140.0, 100.0], [140.0, 120.0], [100.0, 120.0]]])
    w = corners_to_params(corners)[0, 4]
    narrow = dense_targets([corners], 224, 56)
    wide = dense_targets([corners], 320, 80, size_unit=224)
    # The same grasp, the same pixel of stride 4 owns it, with the same size target.
    i, j = np.unravel_index(np.argmax(wide[0, 0]), wide[0, 0].shape)
    assert (i, j) == np.unravel_index(np.argmax(narrow[0, 0]), narrow[0, 0].shape)
    assert wide[0, 3, i, j] == pytest.approx(np.log(w / 224)) == narrow[0, 3, i, j]


def test_training_with_wide_views_beside_mixed_crops(tmp_path: Path) -> None:
    out = tmp_path / "wide"
    args = get_args_parser().parse_args(
        ["--data", f"cornell[6]:{CORNELL}", "--mix", f"crops[12]:{CROPS}", "--mix-fraction", "0.5",
         "--head", "dense", "--classify", "--input-size", "64", "--view-size", "96", "--head-channels", "16",
         "--epochs", "1", "--batch-size", "4", "--val-fraction", "0", "--threads", "2", "--no-progress",
         "--no-plot", "--out", str(out)]
    )  # fmt: skip
    metrics = main(args)
    assert np.isfinite(metrics["train_loss"]) and metrics["train_class"] > 0
    assert read_checkpoint(out / "last.pt")["train"]["view_size"] == 96
    direct = ["--data", f"cornell[2]:{CORNELL}", "--head", "direct", "--input-size", "64",
                  "--view-size", "96", "--epochs", "1", "--val-fraction", "0", "--no-progress", "--no-plot",
                  "--out", str(tmp_path / "direct")]  # fmt: skip
    with pytest.raises(ValueError, match="only the dense head"):
        main(get_args_parser().parse_args(direct))
