"""``grasp-cv``: k-fold cross-validation of grasp detectors, printed as the paper's tables (Redmon & Angelova 2015).

Folds come from :func:`training.data.splits.kfold` over the ``--data`` images
(``image``: images at random; ``object``: all images of one object in one
fold). Only ``--data`` images are ever tested; ``--extra`` datasets (Jacquard,
synthetic) join the training side of every fold. A test image scores when its
top-ranked grasp is correct by the rectangle metric (:mod:`service.geometry`);
the accuracy is over all images (each is tested exactly once).

Modes:

* ``cached`` (default): the pretrained backbone is frozen and the features of
  ``--views`` augmented views per training image (and of the test-time view of
  every image) are computed once (:mod:`training.features`); every fold and
  model kind then trains only its head on them.
* ``finetune``: every fold trains the whole network from images
  (:func:`training.loop.fit`); the only choice for the random-init AlexNet.

Writes ``cv.json`` and ``cv.md`` into ``--out`` and prints the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from training.args import add_train_args, model_config_from_args, train_config_from_args
from training.cv_cached import run_cached
from training.cv_config import HEAD_KINDS, MODES, PROTOCOLS, CVConfig, ModelKind
from training.cv_fold import evaluate_fold, fit_fold
from training.cv_report import (
    fold_result,
    markdown_table,
    object_key,
    summarize,
    time_per_image,
    training_seconds,
)
from training.data.records import GraspRecord
from training.data.splits import SPLITS, kfold
from training.models import completed_epochs, load_checkpoint
from training.optim import set_threads
from training.views import categories_of, load_samples


def run_finetune(
    cfg: CVConfig, records: Sequence[GraspRecord], extra: Sequence[GraspRecord], kinds: Sequence[ModelKind]
) -> dict[str, Any]:
    # Categories of the training side too: Jacquard folds (no categories) train the bundled model's class head
    # on the Cornell images beside them, as the final model does.
    categories = categories_of([*records, *extra])
    results: dict[str, Any] = {}
    for kind in kinds:
        mcfg = cfg.model_config(kind, len(categories))
        per_split: dict[str, Any] = {}
        ms = None
        for split in cfg.splits:
            folds = []
            for f, (tr, te) in enumerate(kfold(records, cfg.folds, split, cfg.train.seed)):
                t1 = time.perf_counter()
                out = Path(cfg.out) / kind.name.replace("/", "_") / split / f"fold{f}"
                train_records = [records[i] for i in tr] + list(extra)
                test_records = [records[i] for i in te]
                fold_cats = categories if kind.classify else []
                if completed_epochs(out / "last.pt") < cfg.train.epochs:
                    fit_fold(cfg, mcfg, out, train_records, test_records, fold_cats)
                else:  # a fold finished by an earlier, interrupted run of the same command
                    print(
                        f"{kind.name} {split} fold {f}: trained before, evaluating {out / 'last.pt'}", file=sys.stderr
                    )
                model, _ = load_checkpoint(out / "last.pt")
                test_samples = load_samples(test_records)

                ev = evaluate_fold(model, test_samples, mcfg, fold_cats, depth=True)
                ids = [r.image_id for r in test_records]
                objs = [object_key(r) for r in test_records]
                result = fold_result(f, len(train_records), ev, time.perf_counter() - t1, ids, objs)
                result["train_seconds"] = training_seconds(out)
                if cfg.eval_no_depth:
                    nd = evaluate_fold(model, test_samples, mcfg, fold_cats, depth=False)
                    result["no_depth_grasp_accuracy"] = nd["grasp_accuracy"]
                    result["no_depth_correct"] = round(nd["grasp_accuracy"] * nd["images"])
                    result["no_depth_correct_per_image"] = [bool(c) for c in nd["correct"]]
                folds.append(result)
                if ms is None:
                    x = torch.zeros(1, mcfg.in_channels, mcfg.input_size, mcfg.input_size)
                    ms = time_per_image(model, x)
                print(f"{kind.name} {split} fold {f}: grasp accuracy {ev['grasp_accuracy']:.3f}", file=sys.stderr)
            per_split[split] = summarize(folds)
        results[kind.name] = {"kind": kind.key, "backbone": kind.backbone, "ms_per_image": ms, **per_split}
    return {"results": results, "categories": categories}


def run(cfg: CVConfig, command: str = "") -> dict[str, Any]:
    """Run the cross-validation and write ``cv.json`` and ``cv.md`` into ``cfg.out``; returns the report."""
    from training.data.sources import parse_sources

    set_threads(cfg.train.threads)
    t0 = time.perf_counter()
    records = parse_sources(cfg.data)
    extra = parse_sources(cfg.extra) if cfg.extra else []
    kinds = [ModelKind.parse(k, cfg.model.backbone) for k in cfg.kinds]
    body = run_cached(cfg, records, extra, kinds) if cfg.mode == "cached" else run_finetune(cfg, records, extra, kinds)
    report = {
        "command": command,
        "config": dataclasses.asdict(cfg),
        "test_images": len(records),
        "extra_train_images": len(extra),
        "torch_threads": torch.get_num_threads(),
        **body,
        "wall_seconds": time.perf_counter() - t0,
    }
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "cv.json").write_text(json.dumps(report, indent=2) + "\n")
    table = markdown_table(report)
    (out / "cv.md").write_text(table)
    return report


#: training flags grasp-cv has no use for: each kind names its head and classes, every fold's backbone is
#: pretrained, a fold is tested once after its last epoch (with and without depth: --eval-no-depth), never plotted
CV_SKIPS = (
    "--head",
    "--classify",
    "--no-pretrained",
    "--validate",
    "--val-no-depth",
    "--no-plot",
    "--init-seed",
    "--mix",
    "--mix-fraction",
)


def get_args_parser(add_help: bool = True) -> argparse.ArgumentParser:
    """The flags of ``grasp-cv``: its own, then the training flags of ``grasp-train`` (:mod:`training.args`)."""
    p = argparse.ArgumentParser(description="k-fold cross-validation with the paper's tables.", add_help=add_help)
    p.add_argument(
        "--data", nargs="+", required=True, help="tested datasets (folds are made of these), e.g. cornell:PATH"
    )
    p.add_argument(
        "--extra", nargs="*", default=[], help="training-only datasets added to every fold: jacquard:PATH ..."
    )
    p.add_argument(
        "--models",
        nargs="+",
        default=CVConfig().kinds,
        help=f"[backbone/]kind, kinds: {HEAD_KINDS}",
    )
    p.add_argument("--split", nargs="+", default=CVConfig().splits, choices=SPLITS)
    p.add_argument("--folds", type=int, default=CVConfig.folds)
    p.add_argument("--mode", default=CVConfig.mode, choices=MODES)
    p.add_argument(
        "--extra-views", type=int, default=CVConfig.extra_views, help="augmented views per --extra image (cached mode)"
    )
    p.add_argument("--out", default=CVConfig.out)
    p.add_argument("--cache-dir", default="", help="keep cached features here and reuse them in later runs")
    p.add_argument("--eval-no-depth", action="store_true", help="also test every fold with its depth removed")
    p.add_argument(
        "--soup",
        type=int,
        default=CVConfig.soup,
        help="finetune: N fine-tunings per fold (N seeds), tested as their average",
    )
    # --- joint protocol (training/joint_cv.py): one training per fold tests every --data set's fold
    p.add_argument("--protocol", default="separate", choices=PROTOCOLS, help="joint: see training/joint_cv.py")
    p.add_argument("--variants", type=int, default=1, help="joint: how many variants this recipe was chosen from")
    p.add_argument("--note", default="", help="joint: one sentence saying what the run is (the report's note)")
    p.add_argument("--crops-views", type=int, default=2, help="joint, cached: augmented views per crops image")
    p.add_argument(
        "--joint-mix",
        type=float,
        default=0.0,
        help="joint, finetune: share of every batch from the RGB-only --data sets' training folds (0: pooled)",
    )
    p.add_argument(
        "--joint-pretrain-epochs",
        type=int,
        default=0,
        help="joint, finetune: first pretrain every fold this many epochs on its RGB-only training folds (0: none)",
    )
    p.add_argument(
        "--joint-warmup-synthetic",
        type=int,
        default=0,
        help="joint, finetune, after that pretraining: one epoch of N synthetic RGB-D scenes (0: none)",
    )
    p.add_argument(
        "--joint-warmup-crops", type=int, default=600, help="joint: RGB-only training images beside them in the warm-up"
    )
    add_train_args(
        p,
        skip=CV_SKIPS,
        help={
            "--backbone": "default backbone of --models",
            "--views": "augmented views per training image (cached: cached once; finetune: per epoch)",
            "--init": "finetune: start every fold from this checkpoint (pretrained on data no fold tests)",
        },
    )
    return p


def main(args: argparse.Namespace, command: str | None = None) -> dict[str, Any]:
    """``grasp-cv``; ``command`` is what the report records as its command line (default: this process's)."""
    cfg = CVConfig(
        data=list(args.data),
        extra=list(args.extra),
        kinds=list(args.models),
        splits=list(args.split),
        folds=args.folds,
        mode=args.mode,
        extra_views=args.extra_views,
        out=args.out,
        cache_dir=args.cache_dir,
        eval_no_depth=args.eval_no_depth,
        soup=args.soup,
        model=model_config_from_args(args, head="direct"),  # a placeholder: each kind names its own head
        train=train_config_from_args(args, data=[], val_data=[]),
    )
    command = command if command is not None else shlex.join(["grasp-cv", *sys.argv[1:]])
    if getattr(args, "protocol", "separate") == "joint":
        from training import joint_cv

        return joint_cv.main(cfg, args, command)
    report = run(cfg, command)
    print(markdown_table(report), end="")
    print(f"wall time {report['wall_seconds']:.0f} s; written to {Path(cfg.out) / 'cv.json'}")
    return report


def cli() -> None:
    main(get_args_parser().parse_args())


if __name__ == "__main__":
    cli()
