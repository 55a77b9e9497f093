"""How well can a category be read from an ImageNet backbone at all? A linear probe on frozen features.

``python -m training.category_probe --crops ../shared/data/cornell-crops --json probe.json`` extracts the
features of every labelled ``cornell-crops`` view (the test-time view, RGB only) with each ``--backbones``
variant, frozen, in eval mode, and fits a multinomial logistic regression (L-BFGS, L2 ``--weight-decay``)
on four of the five object-wise folds (:func:`training.data.splits.object_blocks`, the crops CV's folds),
scoring the fifth. Two poolings of the last feature map: ``global`` (the mean over the view) and ``grasp``
(the mean over the cells around the labelled grasp centres: the object, not the table). The accuracy is
per view with a 95 % bootstrap interval over objects (:mod:`training.intervals`), beside the training
side's most common category.

It is a reference for the category head, not a model: a fine-tuned head that scores near the probe has
learnt about what ImageNet features hold about these categories on these views.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from service.preprocess import PreprocessSpec
from training.data.categories import CATEGORIES
from training.data.crops import find_crops
from training.data.records import GraspRecord, load_sample
from training.data.sources import evenly_spread
from training.data.splits import object_blocks
from training.intervals import format_ci, majority_baseline, score
from training.joint_cv import git_commit
from training.models.efficientnet import VARIANTS, EfficientNetLiteFeatures
from training.views import GraspViews, collate

POOLS = ("global", "grasp")


def pooled_features(
    records: Sequence[GraspRecord], backbone: str, batch_size: int = 32, progress: bool = True
) -> dict[str, torch.Tensor]:
    """``{pool: (N, C) float32}`` of the frozen ImageNet ``backbone`` over the records' test-time views."""
    from tqdm import tqdm

    spec = PreprocessSpec.for_layout("rgbd", normalization="imagenet")
    views = GraspViews([load_sample(r) for r in records], spec, CATEGORIES, train=False, depth=False)
    net = EfficientNetLiteFeatures(3, spec.input_size, pretrained=True, backbone=backbone).eval()
    out: dict[str, list[torch.Tensor]] = {p: [] for p in POOLS}
    loader = DataLoader(views, batch_size=batch_size, collate_fn=collate)
    with torch.no_grad(), tqdm(total=len(views), desc=backbone, unit="view", disable=not progress) as bar:
        for batch in loader:
            f = net(batch.x[:, :3])  # the RGB channels: the ImageNet stem
            side = f.shape[-1]
            mask = torch.zeros(f.shape[0], 1, side, side)
            for i, corners in enumerate(batch.corners):
                cells = np.clip((corners.mean(axis=1) * side / spec.input_size).astype(int), 0, side - 1)
                mask[i, 0, cells[:, 1], cells[:, 0]] = 1.0
            mask = F.max_pool2d(mask, 3, stride=1, padding=1)  # and the cells around them
            out["global"].append(f.mean(dim=(2, 3)))
            out["grasp"].append((f * mask).sum(dim=(2, 3)) / mask.sum(dim=(2, 3)).clamp_min(1.0))
            bar.update(len(batch.corners))
    return {p: torch.cat(v) for p, v in out.items()}


def fit_linear(x: torch.Tensor, y: torch.Tensor, weight_decay: float, max_iter: int = 300) -> torch.nn.Linear:
    """A multinomial logistic regression ``(N, C) -> categories`` fitted by L-BFGS with an L2 penalty."""
    torch.manual_seed(0)
    linear = torch.nn.Linear(x.shape[1], len(CATEGORIES))
    opt = torch.optim.LBFGS(linear.parameters(), max_iter=max_iter, history_size=20, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = F.cross_entropy(linear(x), y) + weight_decay * linear.weight.pow(2).sum()
        loss.backward()  # type: ignore[no-untyped-call]
        return loss

    opt.step(closure)  # type: ignore[no-untyped-call]
    return linear


def probe_folds(feats: torch.Tensor, labels: torch.Tensor, folds: np.ndarray, weight_decay: float) -> np.ndarray:
    """Per view: is the category predicted by a logistic regression fitted on the other folds right?"""
    x = (feats - feats.mean(0)) / (feats.std(0) + 1e-6)
    hits = np.zeros(len(labels), dtype=bool)
    for k in np.unique(folds):
        train, test = torch.from_numpy(folds != k), folds == k
        linear = fit_linear(x[train], labels[train], weight_decay)
        with torch.no_grad():
            hits[test] = (linear(x[test]).argmax(1) == labels[test]).numpy()
    return hits


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m training.category_probe",
        description="Linear probe of categories on frozen ImageNet features, object-wise folds of cornell-crops.",
    )
    p.add_argument("--crops", default="../shared/data/cornell-crops", help="the cornell-crops/ folder")
    p.add_argument(
        "--backbones", nargs="+", default=["efficientnet_lite0"], choices=sorted(VARIANTS), metavar="BACKBONE",
        help=f"frozen ImageNet backbones, one of {', '.join(sorted(VARIANTS))}",
    )  # fmt: skip
    p.add_argument("--weight-decay", type=float, nargs="+", default=[1e-3, 1e-2], help="L2 weights tried")
    p.add_argument("--folds", type=int, default=5)
    p.add_argument("--limit", type=int, default=0, help="at most this many views, spread evenly (0: all)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--json", type=Path, help="write the report here")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(args: argparse.Namespace) -> dict[str, Any]:
    if args.threads:
        torch.set_num_threads(args.threads)
    records = [r for r in find_crops(args.crops) if r.category]
    if args.limit:
        records = evenly_spread(records, args.limit)
    if not records:
        raise SystemExit(f"{args.crops}: no view with a category (objects.csv)")
    folds = object_blocks(records, args.folds)
    labels = torch.tensor([CATEGORIES.index(str(r.category)) for r in records])
    objects = [r.object_id for r in records]
    cats = [r.category for r in records]
    majority: list[bool | None] = [None] * len(records)
    for k in range(args.folds):
        test = np.flatnonzero(folds == k)
        train_cats = [c for c, f in zip(cats, folds, strict=True) if f != k]
        for i, hit in zip(test, majority_baseline(train_cats, [cats[i] for i in test]), strict=True):
            majority[i] = hit
    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    for backbone in args.backbones:
        t = time.perf_counter()
        feats = pooled_features(records, backbone, progress=not args.no_progress)
        seconds = round(time.perf_counter() - t, 1)
        for pool in POOLS:
            for wd in args.weight_decay:
                s = score(list(probe_folds(feats[pool], labels, folds, wd)), objects)
                rows.append({"backbone": backbone, "pool": pool, "weight_decay": wd, **s, "feature_seconds": seconds})
                print(f"{backbone:20s} {pool:7s} wd {wd:<7g} {format_ci(s['mean'], s['ci95'])}", file=sys.stderr)
    base = score(majority, objects)
    report = {
        "command": "python -m training.category_probe " + " ".join(sys.argv[1:]),
        "note": "linear probe of the 15 categories on frozen ImageNet features, object-wise folds of cornell-crops",
        "date": date.today().isoformat(),
        "commit": git_commit(),
        "views": len(records),
        "objects": len(set(objects)),
        "folds": args.folds,
        "variants": len(rows),
        "most_common_category": base,
        "results": rows,
        "wall_seconds": round(time.perf_counter() - t0, 1),
    }
    print(f"most common category of the training side: {format_ci(base['mean'], base['ci95'])}", file=sys.stderr)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return report


def cli() -> None:
    main(get_args_parser().parse_args())


if __name__ == "__main__":
    cli()
