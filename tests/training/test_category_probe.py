"""The category probe (training/category_probe.py): its fit on features that hold the answer, and a real run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from tests.conftest import CROPS
from training.category_probe import get_args_parser, main, probe_folds


def test_probe_reads_a_category_the_features_hold_and_not_one_they_do_not() -> None:
    rng = np.random.default_rng(0)
    labels = torch.from_numpy(rng.integers(0, 15, size=300))
    folds = np.arange(300) % 5
    noise = torch.from_numpy(rng.normal(size=(300, 15))).float()
    informative = torch.nn.functional.one_hot(labels, 15).float() * 3 + 0.5 * noise
    assert probe_folds(informative, labels, folds, 1e-3).mean() > 0.9
    assert probe_folds(noise, labels, folds, 1e-3).mean() < 0.2  # chance is 1/15


def test_run_on_real_crop_views_writes_a_report_with_intervals(tmp_path: Path) -> None:
    out = tmp_path / "probe.json"
    args = get_args_parser().parse_args(
        ["--crops", str(CROPS), "--limit", "60", "--weight-decay", "1e-2", "--json", str(out), "--no-progress"]
    )
    report = main(args)
    assert json.loads(out.read_text()) == report
    assert report["views"] == 60 and report["objects"] >= 5 and report["commit"] is not None
    assert [(r["backbone"], r["pool"]) for r in report["results"]] == [
        ("efficientnet_lite0", "global"),
        ("efficientnet_lite0", "grasp"),
    ]
    for r in [*report["results"], report["most_common_category"]]:
        lo, hi = r["ci95"]
        assert 0.0 <= lo <= r["mean"] <= hi <= 1.0 and r["images"] == 60
