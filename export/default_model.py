"""``make default-model``: rebuild the bundled model ``service/models/default.onnx`` (+ ``default.json``) from scratch.

Two recipes (docs/training.md, "The bundled recipe"), every stage a ``grasp-train`` / ``grasp-cv`` run of its own,
each resumable (a stage whose output is complete is skipped; a stage cut short resumes from its checkpoint).

``--recipe staged-mixed`` (the default, the bundled model's): the stages of ``staged`` below, with the 15
categories of ``cornell-crops/objects.csv`` learnt from the crops (a dense class map) and the crops kept in
``--mix-fraction`` of every fine-tuning batch (no forgetting):

1. ``pretrain`` on ``cornell-crops`` (one view, categories), 1b. ``warmup`` (synthetic RGB-D beside crops);
2. ``cv`` (with ``--cv``): those stages and the fine-tuning once per fold of the joint cross-validation
   (``grasp-cv --protocol joint``): object-wise folds over ``cornell-crops`` (blocks of object ids),
   ``cornell/`` and ``jacquard/`` at once, each fold trained only on its training side and tested on all
   three (RGB-D sets with and without depth), with 95 % intervals over objects. Written to
   ``WORK/cv-joint/cv.json``; ``--int8-cv`` then scores int8 against fp32 on the same folds;
3. ``final``: the fine-tuning on every Cornell and Jacquard image, the crops mixed into every batch;
4. ``export``: as below.

``--recipe staged`` (the bundles up to 2026-12-21):

1. ``pretrain``: the dense head on an ImageNet EfficientNet-Lite0, fine-tuned end to end (the stem and
   first ``--freeze-blocks`` blocks frozen) on ``cornell-crops`` alone: RGB only, data that no fold
   tests. 5 % of its scenes are held out for validation.
1b. ``warmup`` (``--warmup-synthetic N``, 600; 0 skips it): from those weights, ``--warmup-epochs`` of ``N``
   synthetic RGB-D scenes (:mod:`training.data.synthetic`, grasps correct by construction) beside ``--warmup-crops``
   crops: the pretraining never sees depth (the crops have none), so without this stage every fold's
   fine-tuning learns its depth features from its own few dozen RGB-D images.
2. ``cv`` (with ``--cv``): object-wise and image-wise 5-fold cross-validation on ``cornell/``, each fold
   fine-tuned from the warmed-up weights on that fold's training images plus Jacquard, with depth
   dropout, tested with and without depth; then object-wise folds over Jacquard's 7 objects (Cornell
   on the training side). Written to ``WORK/cv-cornell/cv.json`` and ``WORK/cv-jacquard/cv.json``.
3. ``final``: the same fine-tuning on every image of ``cornell/`` and ``jacquard/``.
4. ``export``: fp32 ONNX + card (depth optional, the cross-validation results), int8 calibrated on the
   final model's training images. ``--precision auto`` (the default) bundles int8 only where the int8
   cross-validation (:mod:`export.int8_cv`, run by ``--int8-cv`` after the object-wise Cornell folds,
   each fold's int8 calibrated on that fold's training images) lost at most one point against fp32,
   with depth and without; else fp32.

``--until STAGE`` stops after that stage (e.g. ``pretrain``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import shlex
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from export import int8_cv
from export.exporter import export_checkpoint, sha256_of
from export.int8_cv import INT8_MAX_LOSS, calibration_inputs
from export.onnx_export import ExportError
from service.card import card_path_for, load_card, save_card
from training.args import RECIPE_MODEL, add_train_args
from training.data.sources import parse_sources
from training.models import completed_epochs
from training.soup import train_soup

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = Path("..") / "shared" / "data"  # relative to the repository: cards never hold this machine's paths
PRECISIONS = ("fp32", "int8")
PRECISION_CHOICES = ("auto", *PRECISIONS)
STAGES = ("pretrain", "warmup", "cv", "final", "export")
RECIPES = ("staged-mixed", "staged")
CV_RUNS = ("cornell-object", "jacquard-object", "cornell-image")
#: the training flags of the recipe this command takes (their defaults, grasp-train's, are the recipe's);
#: ``--precision`` is the training's as ``--train-precision`` (``--precision`` picks the bundled model's)
RECIPE_OPTIONS = (
    "--layout", "--normalization", "--depth-mode", "--views", "--depth-dropout", "--depth-cutout",
    "--freeze-blocks", "--batch-size", "--lr", "--precision", "--freeze-backbone", "--head-channels",
)  # fmt: skip


def _progress(msg: str) -> None:
    print(f"[default-model {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _train(out: Path, argv: list[str], epochs: int) -> Path:
    """One ``grasp-train`` run into ``out``, skipped when complete, resumed when cut short."""
    from training.train import get_args_parser, main

    last = out / "last.pt"
    done = completed_epochs(last)
    if done >= epochs:
        _progress(f"{out.name}: complete ({done} epochs), skipped")
        return last
    args = [*argv, "--epochs", str(epochs), "--out", str(out)]
    if done:
        _progress(f"{out.name}: resuming after epoch {done}")
        args += ["--resume", str(last)]
    main(get_args_parser().parse_args(args), command=shlex.join(["grasp-train", *args]))
    return last


def _cv(argv: list[str]) -> dict[str, Any]:
    """One ``grasp-cv`` run (it skips the folds an earlier run of it finished)."""
    from training.cv import get_args_parser, main

    return main(get_args_parser().parse_args(argv), command=shlex.join(["grasp-cv", *argv]))


@dataclass
class Runners:
    """What runs the stages' commands (a test passes recording ones to read the commands without training)."""

    train: Callable[[Path, list[str], int], Path] = _train
    cv: Callable[[list[str]], dict[str, Any]] = _cv
    soup: Callable[[Path, int, Callable[[Path, int], Path]], Any] = train_soup


def recipe_args(a: argparse.Namespace) -> list[str]:
    """Options shared by every fine-tuning stage."""
    return [
        "--head", "dense", "--layout", a.layout, "--normalization", a.normalization, "--depth-mode", a.depth_mode,
        "--optimizer", "adamw", "--lr", str(a.lr), "--weight-decay", "1e-4", "--backbone-lr-scale", "0.3",
        "--batch-size", str(a.batch_size), "--freeze-blocks", str(a.freeze_blocks), "--precision", a.train_precision,
        "--max-rotation", "180", "--max-translation", "50", *_model_args(a),
    ]  # fmt: skip


def _model_args(a: argparse.Namespace) -> list[str]:
    """The encoder frozen and the decoder's width, spelt out only where they differ from grasp-train's defaults
    (so that the recipes' recorded commands stay as they were): ``multi-object`` sets both."""
    out = ["--freeze-backbone"] if a.freeze_backbone else []
    if a.head_channels != RECIPE_MODEL.head_channels:
        out += ["--head-channels", str(a.head_channels)]
    return out


def warmup_args(a: argparse.Namespace, init: Path, crops: Path) -> list[str]:
    """Stage 1b's data and start (the recipe's options are added by the caller)."""
    return [
        "--data", f"synthetic:{a.warmup_synthetic}:{a.synthetic_seed}", f"crops[{a.warmup_crops}]:{crops}",
        "--val-fraction", "0", "--validate", "last", "--views", "1", "--init", str(init),
    ]  # fmt: skip


def _sources(a: argparse.Namespace) -> tuple[str, str, str]:
    data = Path(a.data)
    return f"cornell:{data / 'cornell'}", f"jacquard:{data / 'jacquard'}", f"crops:{data / 'cornell-crops'}"


def _finetune_args(a: argparse.Namespace, init: Path) -> list[str]:
    """Stages 2 and 3: from the warmed-up (or pretrained) weights, with depth dropout."""
    return [
        "--init", str(init), "--views", str(a.views), "--depth-dropout", str(a.depth_dropout),
        "--depth-cutout", str(a.depth_cutout),
    ]  # fmt: skip


def _cv_runs(a: argparse.Namespace, common: list[str], init: Path) -> dict[str, list[str]]:
    """Stage 2's ``grasp-cv`` command lines, by run name (without their ``--out``)."""
    cornell, jacquard, _ = _sources(a)
    cv_common = [
        "--mode", "finetune", "--epochs", str(a.finetune_epochs),
        "--eval-no-depth", "--soup", str(a.soup), *[x for x in common if x not in ("--head", "dense")],
        *_finetune_args(a, init),
    ]  # fmt: skip
    # Cornell's objects.csv has categories: the bundled model's class head is cross-validated with them.
    cornell_cv = ["--data", cornell, "--extra", jacquard, "--folds", str(a.cornell_folds), "--models", "dense+cls"]
    # Jacquard's folds train the bundled model's own head: its class head learns on the Cornell images beside them.
    jacquard_cv = ["--data", jacquard, "--extra", cornell, "--split", "object", "--folds", str(a.jacquard_folds)]
    runs = {
        "cornell-object": [*cornell_cv, "--split", "object"],
        "jacquard-object": [*jacquard_cv, "--models", "dense+cls"],
        "cornell-image": [*cornell_cv, "--split", "image"],
    }  # object-wise first: unseen objects are what the model is judged by
    return {name: [*runs[name], *cv_common] for name in a.cv_runs}


def _int8_cv(cv_dir: Path, what: str) -> None:
    """``--int8-cv``: int8 against fp32 on the folds of the cross-validation in ``cv_dir`` -> its ``int8_cv.json``."""
    if not (cv_dir / "cv.json").is_file():
        raise SystemExit(f"--int8-cv needs {what}: add --cv")
    _progress(f"stage 2: int8 against fp32 on the folds of {what} -> {cv_dir / 'int8_cv.json'}")
    rep = int8_cv.run(cv_dir, command="make default-model --int8-cv")
    (cv_dir / "int8_cv.json").write_text(json.dumps(rep, indent=2) + "\n")


def _cross_validate(a: argparse.Namespace, work: Path, common: list[str], init: Path, run: Runners) -> dict[str, Any]:
    """Stage 2 (with ``--cv``, ``--int8-cv``): the reports by run name, those of earlier runs in ``work`` too."""
    cv_reports: dict[str, Any] = {}
    if a.cv:
        for name, argv in _cv_runs(a, common, init).items():
            out = work / f"cv-{name}"
            _progress(f"stage 2: cross-validation {name} -> {out}")
            cv_reports[name] = run.cv([*argv, "--out", str(out)])
    if a.int8_cv:
        _int8_cv(work / "cv-cornell-object", "the object-wise Cornell cross-validation")
    for name in CV_RUNS:  # cross-validations run earlier into the same work folder go on the card too
        f = work / f"cv-{name}" / "cv.json"
        if name not in cv_reports and f.is_file():
            cv_reports[name] = json.loads(f.read_text())
    return cv_reports


def _final(a: argparse.Namespace, work: Path, common: list[str], init: Path, run: Runners) -> Path:
    """Stage 3: the fine-tuning on every Cornell and Jacquard image (``--soup N``: N of them, averaged)."""
    cornell, jacquard, _ = _sources(a)
    final_args = ["--data", cornell, jacquard, "--val-fraction", "0", "--validate", "last", "--classify", *common]
    finetune = _finetune_args(a, init)
    final = work / "final" / "last.pt"
    if a.soup <= 1:
        return run.train(work / "final", [*final_args, *finetune], a.finetune_epochs)
    if completed_epochs(final) < a.finetune_epochs:
        seeds = ["--init-seed", "0"]  # the members' fresh weights alike (training.soup)
        run.soup(
            work / "final",
            a.soup,
            lambda out, i: run.train(out, [*final_args, *finetune, "--seed", str(i), *seeds], a.finetune_epochs),
        )
        _progress(f"final: the weight average of {a.soup} fine-tunings -> {final}")
    return final


def build(a: argparse.Namespace, run: Runners | None = None) -> dict[str, Any]:
    """Every stage up to ``a.until``; ``run``: what runs the commands (default: grasp-train and grasp-cv here)."""
    run = run or Runners()
    t0 = time.perf_counter()
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    _, _, crops = _sources(a)
    common = recipe_args(a) + (["--no-progress"] if a.no_progress else [])
    if a.recipe == "staged-mixed":
        return _build_staged_mixed(a, work, common, run, t0)

    _progress("stage 1: pretrain on cornell-crops (RGB only)")
    pre = run.train(
        work / "pretrain",
        ["--data", crops, "--val-fraction", "0.05", "--views", "1", "--val-no-depth", *common],
        a.pretrain_epochs,
    )
    if a.until == "pretrain":
        return {"pretrain": str(pre)}
    if a.warmup_synthetic:
        _progress(f"stage 1b: depth warm-up on {a.warmup_synthetic} synthetic RGB-D scenes + {a.warmup_crops} crops")
        pre = run.train(work / "warmup", warmup_args(a, pre, Path(a.data) / "cornell-crops") + common, a.warmup_epochs)
    if a.until == "warmup":
        return {"warmup": str(pre)}
    cv_reports = _cross_validate(a, work, common, pre, run)
    if a.until == "cv":
        return {"cv": {k: _cv_summary(r) for k, r in cv_reports.items()}}
    _progress("stage 3: final fine-tuning on every Cornell and Jacquard image")
    final = _final(a, work, common, pre, run)
    if a.until == "final":
        return {"final": str(final)}
    return _export(a, work, final, cv_reports, t0)


def _joint_cv_args(a: argparse.Namespace, common: list[str]) -> list[str]:
    """``--recipe staged-mixed``'s cross-validation: the same stages, per fold, on that fold's training side."""
    cornell, jacquard, crops = _sources(a)
    return [
        "--protocol", "joint", "--mode", "finetune", "--models", "dense+cls",
        "--data", crops, cornell, jacquard, "--folds", str(a.cornell_folds),
        "--joint-mix", str(a.mix_fraction), "--joint-pretrain-epochs", str(a.pretrain_epochs),
        "--joint-warmup-synthetic", str(a.warmup_synthetic), "--joint-warmup-crops", str(a.warmup_crops),
        "--epochs", str(a.finetune_epochs), *[x for x in common if x not in ("--head", "dense")],
        "--views", str(a.views), "--depth-dropout", str(a.depth_dropout), "--depth-cutout", str(a.depth_cutout),
    ]  # fmt: skip


def _build_staged_mixed(
    a: argparse.Namespace, work: Path, common: list[str], run: Runners, t0: float
) -> dict[str, Any]:
    """``--recipe staged-mixed``: the stages of ``staged`` with the 15 categories learnt from the crops and the
    crops kept in ``--mix-fraction`` of every fine-tuning batch; its cross-validation is the joint one."""
    cornell, jacquard, crops = _sources(a)
    # As each fold's stages before its fine-tuning (training.joint_cv.pretrain_fold): one view, categories, no
    # depth dropout (the crops have no depth; the synthetic scenes are there to teach it).
    stage = ["--val-fraction", "0", "--validate", "last", "--views", "1", "--depth-dropout", "0.0", "--classify"]
    _progress("stage 1: pretrain on cornell-crops (RGB only, 15 categories)")
    init = run.train(work / "pretrain", ["--data", crops, *stage, *common], a.pretrain_epochs)
    if a.until == "pretrain":
        return {"pretrain": str(init)}
    if a.warmup_synthetic:
        _progress(f"stage 1b: depth warm-up on {a.warmup_synthetic} synthetic RGB-D scenes + {a.warmup_crops} crops")
        data = [
            "--data",
            f"synthetic:{a.warmup_synthetic}:{a.synthetic_seed}",
            f"crops[{a.warmup_crops}]:{Path(a.data) / 'cornell-crops'}",
        ]
        init = run.train(work / "warmup", [*data, *stage, "--init", str(init), *common], a.warmup_epochs)
    if a.until == "warmup":
        return {"warmup": str(init)}
    cv_reports: dict[str, Any] = {}
    cv_dir = work / "cv-joint"
    if a.cv:
        _progress(f"stage 2: joint cross-validation (crops, Cornell, Jacquard; object-wise) -> {cv_dir}")
        cv_reports["joint"] = run.cv([*_joint_cv_args(a, common), "--out", str(cv_dir)])
    elif (cv_dir / "cv.json").is_file():
        cv_reports["joint"] = json.loads((cv_dir / "cv.json").read_text())
    if a.int8_cv:
        _int8_cv(cv_dir, "the joint cross-validation")
    if a.until == "cv":
        return {"cv": {k: _cv_summary(r) for k, r in cv_reports.items()}}
    _progress("stage 3: fine-tuning on every Cornell and Jacquard image, the crops in every batch")
    final = run.train(
        work / "final",
        [
            "--data", cornell, jacquard, "--mix", crops, "--mix-fraction", str(a.mix_fraction),
            "--val-fraction", "0", "--validate", "last", "--classify", *common, *_finetune_args(a, init),
        ],
        a.finetune_epochs,
    )  # fmt: skip
    if a.until == "final":
        return {"final": str(final)}
    return _export(a, work, final, cv_reports, t0, cv_dir / "int8_cv.json")


def _export(
    a: argparse.Namespace,
    work: Path,
    final: Path,
    cv_reports: dict[str, Any],
    t0: float,
    int8_cv_path: Path | None = None,
) -> dict[str, Any]:
    """Stage 4: fp32 and int8 ONNX exports of ``final``; the chosen one (``--precision``) bundled with its card."""
    cornell, jacquard, _ = _sources(a)
    data = Path(a.data)
    int8_cv_path = int8_cv_path or work / "cv-cornell-object" / "int8_cv.json"
    _progress("stage 4: export")
    cross_validation = {name: _cv_summary(r) for name, r in cv_reports.items()} or None
    version = a.version or dt.date.today().isoformat().replace("-", ".")
    wide = a.head_channels != RECIPE_MODEL.head_channels
    decoder = f"a {a.head_channels}-channel decoder" if wide else "a light decoder"
    encoder = "a frozen" if a.freeze_backbone else "a fine-tuned"
    desc = (
        f"Dense (pixel-wise) grasp maps and a category map from {decoder} over {encoder} ImageNet "
        f"EfficientNet-Lite0 ({a.layout.upper()} input, depth as "
        f"{'height above the table' if a.depth_mode == 'table' else 'range'}); depth optional: "
    )
    if a.recipe == "staged-mixed":
        desc += (
            "pretrained on RGB-only Cornell crop views (15 categories, 209 objects)"
            + (", warmed up on synthetic RGB-D scenes" if a.warmup_synthetic else "")
            + f", fine-tuned on Cornell and Jacquard RGB-D with depth dropout, {a.mix_fraction:.0%} of every batch "
            "crop views."
        )
    else:
        desc += (
            "pretrained on RGB-only Cornell views"
            + (", warmed up on synthetic RGB-D scenes" if a.warmup_synthetic else "")
            + ", fine-tuned on Cornell and Jacquard RGB-D with depth dropout."
        )
    candidates: dict[str, Path] = {}
    spec = None  # the fp32 export's (the first): int8 calibrates through the same preprocessing
    for precision in PRECISIONS:
        out = work / "export" / f"{a.name}-{precision}.onnx"
        calib = None
        if precision == "int8":
            # Calibrated as the int8 cross-validation calibrates each fold: on the model's own training images
            # (here all of them, Cornell and Jacquard; never a test fold there), each with and without depth.
            assert spec is not None
            calib = calibration_inputs(parse_sources([cornell, jacquard]), spec, 128)
        try:
            exported = export_checkpoint(
                final, out, int8=precision == "int8", calib_inputs=calib, parity_data=str(data / "cornell"),
                name=a.name, version=version, description=desc, cross_validation=cross_validation, log=_progress,
            )  # fmt: skip
        except ExportError as exc:
            if precision == "fp32":
                raise
            _progress(f"int8 export failed its check, fp32 only: {exc}")
            continue
        spec = spec or exported.spec()
        candidates[precision] = out
    int8_report = json.loads(int8_cv_path.read_text()) if int8_cv_path.is_file() else None
    chosen = a.precision
    if chosen == "auto":
        chosen = choose_precision(int8_report, "int8" in candidates)
    if chosen not in candidates:
        raise SystemExit(f"--precision {a.precision}: that export failed (see above)")
    src = candidates[chosen]
    dest_dir = Path(a.out)
    dest_dir.mkdir(parents=True, exist_ok=True)
    dest = dest_dir / f"{a.name}.onnx"
    shutil.copyfile(src, dest)
    card = load_card(src)
    card.onnx = card.onnx.model_copy(update={"file": dest.name, "sha256": sha256_of(dest)})
    card.training = {
        **card.training,
        "how": "make default-model (python -m export.default_model); see export/default_model.py",
        "wall_seconds": round(time.perf_counter() - t0, 1),
    }
    card.evaluation = {**card.evaluation, "bundled_precision": chosen}
    if int8_report is not None:
        card.evaluation["int8_cross_validation"] = {
            k: int8_report["object"][k]
            for k in ("fp32", "int8", "fp32_no_depth", "int8_no_depth", "int8_loss", "int8_loss_no_depth",
                      "int8_within_bound")
            if k in int8_report["object"]
        }  # fmt: skip
    save_card(card, card_path_for(dest))
    _progress(f"bundled {chosen}: {dest} ({dest.stat().st_size / 1e6:.1f} MB)")
    summary = {"out": str(dest), "precision": chosen, "cross_validation": cross_validation}
    print(json.dumps(summary, indent=2))
    return summary


def choose_precision(int8_report: dict[str, Any] | None, int8_exported: bool) -> str:
    """``--precision auto``: int8 where it exported and its cross-validation lost at most
    :data:`~export.int8_cv.INT8_MAX_LOSS` with depth and without, else fp32 (saying why)."""
    if int8_report is None:
        _progress("int8 not cross-validated (run with --cv --int8-cv): bundling fp32")
        return "fp32"
    obj = int8_report["object"]
    losses = ", ".join(f"{k} {100 * v:+.1f} points" for k, v in obj.items() if k.startswith("int8_loss"))
    if obj["int8_within_bound"] and int8_exported:
        _progress(f"int8 cross-validated within {INT8_MAX_LOSS:.0%} of fp32 ({losses}): bundling int8")
        return "int8"
    _progress(f"int8 loses more than {INT8_MAX_LOSS:.0%} against fp32 ({losses}) or failed export: bundling fp32")
    return "fp32"


JOINT_KEYS = (
    "images", "objects", "grasp_accuracy", "grasp_accuracy_ci95", "fold_accuracies", "class_accuracy",
    "class_accuracy_ci95", "pooled_class_accuracy", "pooled_class_accuracy_ci95", "majority_class_accuracy",
)  # fmt: skip


def _cv_summary(report: dict[str, Any]) -> dict[str, Any]:
    """The card's view of a ``grasp-cv`` report: per split, mean and per-fold accuracy, with and without depth
    (a joint report: per test set and condition, with the 95 % intervals over objects)."""
    out: dict[str, Any] = {"command": report.get("command"), "wall_seconds": report.get("wall_seconds")}
    if report.get("protocol") == "joint":
        out.update(protocol="joint", model=report.get("model"), variants=report.get("variants"))
        for name, res in report["results"].items():
            out[name] = {"split": res["split"]} | {
                cond: {k: res[cond][k] for k in JOINT_KEYS if k in res[cond]} for cond in ("rgbd", "rgb") if cond in res
            }
        return out
    res = next(iter(report["results"].values()))
    for split in ("image", "object"):
        if split in res:
            r = res[split]
            out[split] = {
                k: r[k]
                for k in (
                    "images", "grasp_accuracy", "fold_accuracies", "no_depth_grasp_accuracy",
                    "no_depth_fold_accuracies", "train_seconds",
                )
                if k in r
            }  # fmt: skip
    return out


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="default-model", description=__doc__.split("\n")[0] if __doc__ else None)
    p.add_argument("--data", default=str(DEFAULT_DATA), help="folder holding cornell/, jacquard/, cornell-crops/")
    p.add_argument("--out", default=str(REPO / "service" / "models"), help="folder of the bundled model")
    p.add_argument("--name", default="default")
    p.add_argument("--version", default=None, help="card version (default: today's date)")
    p.add_argument("--work", default="runs/default-model", help="checkpoints, cross-validation, exports")
    p.add_argument("--cv", action="store_true", help="run the cross-validation (stage 2; hours on 2 cores)")
    p.add_argument("--cv-runs", nargs="+", default=list(CV_RUNS), choices=CV_RUNS, help="which cross-validations")
    p.add_argument("--cornell-folds", type=int, default=5)
    p.add_argument("--jacquard-folds", type=int, default=7, help="Jacquard's 7 sample objects: one fold each")
    p.add_argument("--until", default="export", choices=STAGES, help="stop after this stage")
    p.add_argument(
        "--recipe",
        default="staged-mixed",
        choices=RECIPES,
        help="staged-mixed (the bundled model's): pretrain on the crops with 15 categories, warm up, fine-tune with "
        "the crops in every batch, cross-validated jointly; staged: the bundles up to 2026-12-21",
    )
    p.add_argument(
        "--mix-fraction", type=float, default=0.5, help="staged-mixed: share of every fine-tuning batch from the crops"
    )
    p.add_argument(
        "--precision",
        default="auto",
        choices=PRECISION_CHOICES,
        help="the bundled model's precision; auto: int8 when its cross-validation (--int8-cv) lost at most 1 point",
    )
    p.add_argument("--int8-cv", action="store_true", help="int8 against fp32 on the object-wise Cornell folds")
    # The defaults are the bundled model's recipe (docs/training.md): each alternative measured scored lower.
    add_train_args(p, only=RECIPE_OPTIONS, rename={"--precision": "--train-precision"})
    p.add_argument("--pretrain-epochs", type=int, default=3)
    p.add_argument(
        "--warmup-synthetic", type=int, default=600, help="synthetic RGB-D scenes of the depth warm-up (0: no warm-up)"
    )
    p.add_argument("--warmup-crops", type=int, default=600, help="cornell-crops images beside them in the warm-up")
    p.add_argument("--warmup-epochs", type=int, default=1)
    p.add_argument("--synthetic-seed", type=int, default=7, help="seed of the warm-up's synthetic scenes")
    p.add_argument("--finetune-epochs", type=int, default=2)
    p.add_argument(
        "--soup", type=int, default=1, help="fine-tune N times (seeds 0..N-1) and average the weights (a model soup)"
    )
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--print-cv-args",
        action="store_true",
        help="print the joint cross-validation's grasp-cv arguments of --recipe staged-mixed (one per line; no "
        "--out) and stop: scripts/joint_finetune_variant.sh runs variants of it",
    )
    return p


def main(args: argparse.Namespace) -> dict[str, Any]:
    if args.print_cv_args:
        common = recipe_args(args) + (["--no-progress"] if args.no_progress else [])
        cv_args = _joint_cv_args(args, common)
        print("\n".join(cv_args))
        return {"cv_args": cv_args}
    return build(args)


def cli() -> None:
    main(get_args_parser().parse_args())


if __name__ == "__main__":
    cli()
