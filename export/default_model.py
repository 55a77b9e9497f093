"""``make default-model``: rebuild the bundled model ``service/models/default.onnx`` (+ ``default.json``) from scratch.

The recipe is ``grasp-cv``'s ``cached`` mode (:mod:`training.cv`) for the kind
``multigrasp+cls`` on a frozen ImageNet EfficientNet-Lite0, so that the
cross-validation on the card measures exactly the recipe that made the model:

1. every real image in ``../shared/data``: Cornell (tested in the
   cross-validation, 8 categories from ``objects.csv``) and Jacquard (training
   only, no categories: label -1, which the class loss ignores);
2. backbone features of ``--views`` augmented views per Cornell image and
   ``--extra-views`` per Jacquard image, computed once
   (:func:`training.features.cache_features`), plus the test-time view of every Cornell image;
3. five-fold cross-validation, object-wise and image-wise, of the MultiGrasp +
   classification head on those features (:func:`training.cv.train_head_on_cache`,
   :func:`training.train.evaluate`, folds from :func:`training.data.splits.kfold`);
4. the final head trained the same way on all images, joined to the backbone
   and saved as an ordinary checkpoint (``model``, ``config``, ``preprocess``,
   ``categories``, ``epoch``, ``optimizer``, ``metrics``, ``data``);
5. ``grasp-export`` of that checkpoint in fp32 and in int8 (calibrated on the Cornell
   images), both evaluated with ``grasp-eval``'s :func:`export.eval.evaluate`; the int8
   model is bundled when it loses at most one point of accuracy against fp32, else the fp32 one.

The model of object-wise fold ``--bench-fold`` (0) is exported too, fp32 and
int8, into ``WORK/holdout/``: ``bench/model_bench.py --holdout-fold 0``
measures those on the objects they never saw, and the int8-or-fp32 choice
is made on them.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import shlex
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import torch

from export.exporter import export_checkpoint, sha256_of
from export.onnx_export import ExportError
from service.card import card_path_for, load_card, save_card

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO.parent / "shared" / "data"
KIND = "multigrasp+cls"
PRECISIONS = ("auto", "fp32", "int8")
#: The int8 model is bundled when it loses at most this much accuracy against fp32.
INT8_MAX_LOSS = 0.01


def _progress(msg: str) -> None:
    print(f"[default-model {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def build(args: argparse.Namespace) -> dict[str, Any]:
    from training.cv import CVConfig, ModelKind, fold_result, summarize, train_head_on_cache
    from training.data.sources import parse_sources
    from training.data.splits import kfold
    from training.features import FeatureCache, cache_features, feature_batches
    from training.models import GraspNet, build_model, save_checkpoint
    from training.train import (
        GraspViews,
        categories_of,
        evaluate,
        freeze,
        load_samples,
        set_threads,
    )

    t_start = time.perf_counter()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    data = [f"cornell:{args.cornell}"]
    extra = [f"jacquard:{args.jacquard}"] if args.jacquard else []
    cfg = CVConfig(
        data=data,
        extra=extra,
        kinds=[KIND],
        splits=list(args.split),
        folds=args.folds,
        mode="cached",
        views=args.views,
        extra_views=args.extra_views,
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        threads=args.threads,
        out=str(work / "cv"),
        progress=not args.no_progress,
    )
    set_threads(cfg.threads)
    records = parse_sources(cfg.data)
    extra_records = parse_sources(cfg.extra) if cfg.extra else []
    categories = categories_of(records)
    kind = ModelKind.parse(KIND, cfg.backbone)
    mcfg = cfg.model_config(kind, len(categories))
    spec = mcfg.preprocess_spec()
    _progress(f"{len(records)} Cornell + {len(extra_records)} Jacquard images, categories {categories}")

    backbone = build_model(mcfg).backbone
    freeze(backbone)
    aug = cfg.train_config(work).augment
    samples = load_samples(records, cfg.progress)
    train_cache = cache_features(
        backbone, GraspViews(samples, spec, categories, True, cfg.views, cfg.seed, aug), progress=cfg.progress
    )
    test_cache = cache_features(backbone, GraspViews(samples, spec, categories, False), progress=cfg.progress)
    extra_cache = None
    if extra_records:
        extra_samples = load_samples(extra_records, cfg.progress)
        extra_cache = cache_features(
            backbone,
            GraspViews(extra_samples, spec, categories, True, cfg.extra_views, cfg.seed + 1, aug),
            progress=cfg.progress,
        )
        del extra_samples
    feature_seconds = time.perf_counter() - t_start
    channels, side = int(test_cache.feats.shape[1]), int(test_cache.feats.shape[2])
    _progress(f"features of {len(train_cache)} + {len(extra_cache or [])} views cached in {feature_seconds:.0f} s")

    def with_extra(cache: FeatureCache) -> FeatureCache:
        return FeatureCache.concat([cache] + ([extra_cache] if extra_cache is not None else []))

    def train_head(cache: FeatureCache, seed: int) -> tuple[torch.nn.Module, torch.optim.Optimizer]:
        return train_head_on_cache(cfg, mcfg, channels, side, cache, seed)

    from export.eval import evaluate as grasp_eval
    from service.runtime import OnnxRuntime
    from service.settings import Settings

    command = shlex.join(["python", "-m", "export.default_model", *sys.argv[1:]])
    recipe = {"kind": KIND, "mode": "cached", **dataclasses.asdict(cfg)}
    version = args.version or f"{dt.datetime.now(dt.UTC):%Y.%m.%d}"
    desc = (
        "MultiGrasp (7 x 7) + 8-way classification on a frozen ImageNet EfficientNet-Lite0, "
        "RGD input (depth in the blue channel); head trained on cached features of augmented views "
        "of the real Cornell and Jacquard images in ../shared/data."
    )

    def save(
        head: torch.nn.Module, opt: torch.optim.Optimizer, train_idx: list[int], path: Path, metrics: dict
    ) -> Path:
        model = GraspNet(mcfg, backbone, head).eval()
        ckpt = {
            "model": model.state_dict(),
            "config": mcfg.to_dict(),
            "preprocess": spec.to_dict(),
            "categories": list(categories),
            "epoch": cfg.epochs,
            "optimizer": opt.state_dict(),
            "metrics": metrics,
            "data": {
                "datasets": data + extra,
                "train_images": len(train_idx) + len(extra_records),
                "cornell_images": len(train_idx),
                "jacquard_images": len(extra_records),
                "command": command,
                "recipe": recipe,
            },
        }
        save_checkpoint(path, ckpt)
        return path

    def export_both(ckpt_path: Path, stem: Path, eval_records: list[Any], cv: Any) -> dict[str, dict[str, Any]]:
        """fp32 and int8 exports of ``ckpt_path`` at ``stem-{precision}.onnx``, each evaluated with grasp-eval."""
        found: dict[str, dict[str, Any]] = {}
        for precision in ("fp32", "int8"):
            out = stem.parent / f"{stem.name}-{precision}.onnx"
            try:
                export_checkpoint(
                    ckpt_path, out, int8=precision == "int8", calib=args.cornell, parity_data=args.cornell,
                    name=args.name, version=version, description=desc, cross_validation=cv, log=_progress,
                )  # fmt: skip
            except ExportError as exc:
                if precision == "fp32":
                    raise
                _progress(f"int8 export failed its check: {exc}")
                continue
            ev = grasp_eval(OnnxRuntime(out, Settings(intra_op_threads=2)), eval_records, progress=False)
            ev.pop("per_image")
            found[precision] = {"path": out, "eval": ev, "size_mb": out.stat().st_size / 1e6}
            _progress(
                f"{out.name}: grasp-eval accuracy {ev['grasp_accuracy']:.3f} on {ev['images']} images, "
                f"{ev['ms_per_image']:.1f} ms/image"
            )
        return found

    cv: dict[str, Any] = {}
    held_out: dict[str, dict[str, Any]] = {}
    for split in cfg.splits:
        folds = []
        for f, (tr, te) in enumerate(kfold(records, cfg.folds, split, cfg.seed)):
            t1 = time.perf_counter()
            head, opt = train_head(with_extra(train_cache.select(tr)), cfg.seed + f)
            ev = evaluate(
                head, feature_batches(test_cache.select(te), cfg.batch_size, False), mcfg.head,
                mcfg.input_size, categories,
            )  # fmt: skip
            folds.append(fold_result(f, len(tr) + len(extra_records), ev, time.perf_counter() - t1))
            _progress(f"cv {split} fold {f}: grasp {ev['grasp_accuracy']:.3f} class {ev['class_accuracy']}")
            if split == "object" and f == args.bench_fold:
                # This fold's model, exported: the benchmark's fp32 / int8 models on objects they never saw.
                path = save(head, opt, tr, work / "holdout" / f"fold{f}.pt", {"held_out_fold": f})
                found = export_both(path, work / "holdout" / f"{args.name}-fold{f}", [records[i] for i in te], None)
                held_out = {p: c["eval"] | {"path": str(c["path"])} for p, c in found.items()}
        cv[split] = summarize(folds)
        _progress(f"cv {split}-wise: grasp accuracy {cv[split]['grasp_accuracy']:.3f}")

    t2 = time.perf_counter()
    train_idx = list(range(len(records)))
    head, opt = train_head(with_extra(train_cache), cfg.seed)
    _progress(
        f"final head trained on {len(train_idx)} + {len(extra_records)} images in {time.perf_counter() - t2:.0f} s"
    )
    cross_validation = (
        {
            "recipe": "the same as this model's (training.recipe)",
            "folds": cfg.folds,
            "tested_on": data,
            "extra_training_data": extra,
            **cv,
        }
        if cv
        else None
    )
    metrics = {"cross_validation": cross_validation} if cross_validation else {}
    ckpt_path = save(head, opt, train_idx, work / "default.pt", metrics)
    candidates = export_both(ckpt_path, work / args.name, records, cross_validation)

    # Quantisation loss judged on unseen objects where measured, else on the (seen) Cornell images.
    basis = held_out if {"fp32", "int8"} <= set(held_out) else {p: c["eval"] for p, c in candidates.items()}
    if args.precision != "auto":
        chosen = args.precision
    elif "int8" in candidates and "int8" in basis:
        loss = basis["fp32"]["grasp_accuracy"] - basis["int8"]["grasp_accuracy"]
        chosen = "int8" if loss <= INT8_MAX_LOSS + 1e-9 else "fp32"
    else:
        chosen = "fp32"
    src = candidates[chosen]["path"]
    dest_dir = Path(args.out)
    dest_dir.mkdir(parents=True, exist_ok=True)
    dest = dest_dir / f"{args.name}.onnx"
    shutil.copyfile(src, dest)
    card = load_card(src)
    wall = time.perf_counter() - t_start
    card.onnx = card.onnx.model_copy(update={"file": dest.name, "sha256": sha256_of(dest)})
    card.training = {
        **card.training,
        "recipe": recipe,
        "how": "make default-model (python -m export.default_model); see export/default_model.py",
        "feature_seconds": round(feature_seconds, 1),
        "wall_seconds": round(wall, 1),
        "machine": f"CPU, {torch.get_num_threads()} torch threads",
    }
    card.evaluation = {
        **card.evaluation,
        "grasp_eval_all_cornell_seen_in_training": {
            p: c["eval"] | {"size_mb": round(c["size_mb"], 2)} for p, c in candidates.items()
        },
        "grasp_eval_held_out_objects": {"object_wise_fold": args.bench_fold, **held_out} if held_out else None,
        "bundled_precision": chosen,
        "precision_rule": f"int8 when it loses at most {INT8_MAX_LOSS:.0%} grasp accuracy against fp32 "
        "(on the held-out objects where measured)",
    }
    save_card(card, card_path_for(dest))
    _progress(f"bundled {chosen}: {dest} ({dest.stat().st_size / 1e6:.1f} MB); total {wall:.0f} s")
    summary = {
        "out": str(dest),
        "precision": chosen,
        "wall_seconds": wall,
        "cross_validation": {s: r["grasp_accuracy"] for s, r in cv.items()},
        "class_accuracy": {s: r["class_accuracy"] for s, r in cv.items()},
        "held_out": {p: r["grasp_accuracy"] for p, r in held_out.items()},
        "grasp_eval_seen": {p: c["eval"]["grasp_accuracy"] for p, c in candidates.items()},
    }
    print(json.dumps(summary, indent=2))
    return summary


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="default-model", description=__doc__.split("\n")[0] if __doc__ else None)
    p.add_argument("--cornell", default=str(DEFAULT_DATA / "cornell"), help="Cornell folder (tested and trained on)")
    p.add_argument("--jacquard", default=str(DEFAULT_DATA / "jacquard"), help="Jacquard folder (training only); ''")
    p.add_argument("--out", default=str(REPO / "service" / "models"), help="folder of the bundled model")
    p.add_argument("--name", default="default")
    p.add_argument("--version", default=None, help="card version (default: today's date)")
    p.add_argument("--work", default=str(REPO / "runs" / "default-model"), help="checkpoint, candidates, logs")
    p.add_argument("--precision", default="auto", choices=PRECISIONS, help="auto: int8 unless it costs > 1 point")
    p.add_argument("--split", nargs="+", default=["object"], choices=("object", "image"))
    p.add_argument("--folds", type=int, default=5)
    p.add_argument("--bench-fold", type=int, default=0, help="also export this object-wise CV fold's model (-1: none)")
    p.add_argument("--views", type=int, default=16, help="augmented views per Cornell image")
    p.add_argument("--extra-views", type=int, default=4, help="augmented views per Jacquard image")
    p.add_argument("--epochs", type=int, default=12)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: every core)")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(args: argparse.Namespace) -> dict[str, Any]:
    return build(args)


def cli() -> None:
    main(get_args_parser().parse_args())


if __name__ == "__main__":
    cli()
