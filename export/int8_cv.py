"""``python -m export.int8_cv --cv RUN``: int8 against fp32 on the folds of a fine-tuned ``grasp-cv`` run.

For every fold of ``RUN/cv.json`` (a ``--mode finetune`` run, which keeps each fold's ``last.pt``):

1. export the fold's checkpoint to fp32 ONNX (``grasp-export``'s checks included);
2. quantise it to int8, calibrated on that fold's training images only (its ``--data`` images outside
   the fold's ``test_ids``, plus its ``--extra`` images), each image once with depth and once without,
   since the model serves both;
3. score both files on the fold's test images through the service's own pipeline
   (:func:`export.eval.evaluate`: decode, centre crop, onnxruntime, ranking), with depth and, where
   the card says depth is optional, without.

The report (``--json``, default ``RUN/int8_cv.json``) holds per fold and in total the fp32 and int8
accuracies and the int8 loss in points; ``make default-model`` bundles int8 only when that loss is at
most one point with and without depth (:data:`INT8_MAX_LOSS`).
"""

from __future__ import annotations

import argparse
import datetime
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from export.eval import evaluate
from export.exporter import export_checkpoint
from export.images import read_rgbd, spread_evenly
from export.quantize import CALIBRATION_METHODS, quantize_int8
from service.card import card_path_for, save_card
from service.preprocess import PreprocessSpec, preprocess
from service.runtime import OnnxRuntime
from service.settings import Settings
from training.data.records import RGB_ONLY_SOURCES, DatasetError, GraspRecord
from training.data.sources import parse_sources
from training.joint_cv import git_commit
from training.models import sha256_of

INT8_MAX_LOSS = 0.01


def _progress(msg: str) -> None:
    print(f"[int8-cv {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def calibration_inputs(records: list[GraspRecord], spec: PreprocessSpec, limit: int) -> np.ndarray:
    """``(2K, C, S, S)``: ``K <= limit / 2`` training images (spread evenly over ``records``) as the service
    preprocesses them, each with its depth and as a camera without depth sends it (no valid pixel)."""
    xs = []
    for r in spread_evenly(records, max(1, limit // 2)):
        rgb, depth = read_rgbd(r)
        xs += [preprocess(rgb, depth, spec)[0], preprocess(rgb, np.zeros_like(depth), spec)[0]]
    return np.stack(xs).astype(np.float32, copy=False)


def run_records(report: dict[str, Any]) -> tuple[list[GraspRecord], list[GraspRecord]]:
    """``(data, extra)``: the records of a ``grasp-cv`` report's ``--data`` and ``--extra`` specs."""
    cfg = report["config"]
    return parse_sources(cfg["data"]), parse_sources(cfg.get("extra") or [])


def fold_records(
    data: list[GraspRecord], extra: list[GraspRecord], fold: dict[str, Any]
) -> tuple[list[GraspRecord], list[GraspRecord]]:
    """``(train, test)`` records of one fold of :func:`run_records`' records, split by the fold's ``test_ids``."""
    test_ids = set(fold["test_ids"])
    test = [r for r in data if r.image_id in test_ids]
    if len(test) != len(test_ids):
        missing = sorted(test_ids - {r.image_id for r in test})
        raise DatasetError(f"fold {fold['fold']}: test images not found in the run's --data: {missing[:5]}")
    return [r for r in data if r.image_id not in test_ids] + extra, test


def export_pair(
    ckpt: Path, train: list[GraspRecord], out: Path, calib_images: int, method: str, parity_data: str
) -> tuple[Path, Path, bool, dict[str, Any]]:
    """A fold's checkpoint as fp32 and int8 ONNX (int8 calibrated on ``train``'s RGB-D images):
    ``(fp32, int8, depth optional, {calibration_images, quantize_seconds})``."""
    out.mkdir(parents=True, exist_ok=True)
    fp32 = out / "fp32.onnx"
    # Parity (ONNX against torch, the export's own check) only compares outputs: any real image will do.
    card = export_checkpoint(ckpt, fp32, parity_data=parity_data, parity_images=16, log=lambda m: None)
    # RGB-only views (crops) have no depth to calibrate with; every RGB-D image is calibrated without it too.
    x = calibration_inputs([r for r in train if r.source not in RGB_ONLY_SOURCES], card.spec(), calib_images)
    int8 = out / "int8.onnx"
    t0 = time.perf_counter()
    quantize_int8(fp32, int8, x, input_name=card.onnx.input, method=method)
    int8_card = card.model_copy(deep=True)
    int8_card.onnx = int8_card.onnx.model_copy(
        update={"file": int8.name, "sha256": sha256_of(int8), "precision": "int8"}
    )
    save_card(int8_card, card_path_for(int8))
    info = {"calibration_images": len(x), "quantize_seconds": round(time.perf_counter() - t0, 1)}
    return fp32, int8, card.depth == "optional", info


def score_pair(fp32: Path, int8: Path, test: list[GraspRecord], depths: tuple[bool, ...]) -> dict[str, Any]:
    """Both files on ``test`` through the service's pipeline, each ``use_depth`` of ``depths``: keys
    ``fp32``, ``int8`` (with depth) and ``*_no_depth``."""
    result: dict[str, Any] = {}
    for precision, path in (("fp32", fp32), ("int8", int8)):
        runtime = OnnxRuntime(path, Settings(intra_op_threads=2))
        for use_depth in depths:
            ev = evaluate(runtime, test, progress=False, use_depth=use_depth)
            key = precision if use_depth else f"{precision}_no_depth"
            result[key] = {
                "correct": int(sum(r["correct"] for r in ev["per_image"])),
                "images": ev["images"],
                "correct_per_image": [bool(r["correct"]) for r in ev["per_image"]],
            }
    return result


def run_fold(
    ckpt: Path,
    train: list[GraspRecord],
    test: list[GraspRecord],
    out: Path,
    calib_images: int,
    method: str,
    parity_data: str,
) -> dict[str, Any]:
    fp32, int8, optional, info = export_pair(ckpt, train, out, calib_images, method, parity_data)
    return {**info, **score_pair(fp32, int8, test, (True, False) if optional else (True,))}


def run_joint(cv_dir: Path, report: dict[str, Any], calib_images: int, method: str) -> dict[str, Any]:
    """A joint report's folds (:mod:`training.joint_cv`): each fold's model once as fp32 and int8, scored on
    every test set's fold (RGB-only sets without depth). ``object``: the RGB-D set's totals, with
    ``int8_within_bound`` over every set and condition; ``sets``: each set's totals."""
    from training.data.sources import parse_source

    specs = {spec.partition(":")[0] or spec: spec for spec in report["config"]["data"]}
    records = {name: parse_source(spec) for name, spec in specs.items()}
    extra = parse_sources(report["config"].get("extra") or [])
    kind = report["model"].replace("/", "_")
    per_set: dict[str, list[dict[str, Any]]] = {name: [] for name in records}
    # The parity check's images: an RGB-D set's (the export compares torch and ONNX on them).
    parity = next(
        (specs[n] for n, rs in records.items() if rs[0].source not in RGB_ONLY_SOURCES), specs[next(iter(specs))]
    )
    folds = report["config"]["folds"]
    for f in range(folds):
        ckpt = cv_dir / kind / "joint" / f"fold{f}" / "last.pt"
        if not ckpt.is_file():
            raise SystemExit(f"{ckpt}: missing; re-run the cross-validation that wrote {cv_dir / 'cv.json'}")
        tests: dict[str, list[GraspRecord]] = {}
        for name, res in report["results"].items():
            cond = "rgbd" if "rgbd" in res else "rgb"
            tests[name] = fold_records(records[name], [], res[cond]["folds"][f])[1]
        test_ids = {r.image_id for t in tests.values() for r in t}
        train = [r for recs in records.values() for r in recs if r.image_id not in test_ids] + extra
        _progress(f"joint fold {f}: {len(train)} calibration candidates")
        fp32, int8, optional, info = export_pair(ckpt, train, ckpt.parent / "onnx", calib_images, method, parity)
        for name, test in tests.items():
            rgb_only = all(r.source in RGB_ONLY_SOURCES for r in test)
            depths = (False,) if rgb_only else ((True, False) if optional else (True,))
            r = score_pair(fp32, int8, test, depths)
            _progress(f"joint fold {f} {name}: " + ", ".join(f"{k} {v['correct']}/{v['images']}" for k, v in r.items()))
            per_set[name].append({"fold": f, "test_ids": [t.image_id for t in test], **info, **r})
    sets = {name: {"folds": fs, **summarize(fs)} for name, fs in per_set.items()}
    rgbd = next((n for n in sets if "fp32" in sets[n]), next(iter(sets)))
    overall = {k: v for k, v in sets[rgbd].items() if k != "folds"}
    overall["int8_within_bound"] = all(s["int8_within_bound"] for s in sets.values())
    return {"object": overall, "sets": sets}


def summarize(folds: list[dict[str, Any]]) -> dict[str, Any]:
    """Totals over folds (accuracy = correct / images over every test image) and int8's loss in points."""
    out: dict[str, Any] = {}
    for key in folds[0]:
        if not isinstance(folds[0][key], dict):
            continue
        correct = sum(f[key]["correct"] for f in folds)
        images = sum(f[key]["images"] for f in folds)
        out[key] = {"grasp_accuracy": correct / images, "correct": correct, "images": images}
    for suffix in ("", "_no_depth"):
        if f"fp32{suffix}" in out:
            loss = out[f"fp32{suffix}"]["grasp_accuracy"] - out[f"int8{suffix}"]["grasp_accuracy"]
            out[f"int8_loss{suffix}"] = loss
    losses = [v for k, v in out.items() if k.startswith("int8_loss")]
    out["int8_within_bound"] = bool(losses) and max(losses) <= INT8_MAX_LOSS
    return out


def run(cv_dir: Path, calib_images: int = 128, method: str = "minmax", command: str = "") -> dict[str, Any]:
    report = json.loads((cv_dir / "cv.json").read_text())
    if report["config"].get("mode") != "finetune":
        raise SystemExit(f"{cv_dir}: a --mode finetune run is needed (its folds keep their checkpoints)")
    t0 = time.perf_counter()
    head = {
        "command": command,
        "note": f"int8 against fp32 on the folds of {cv_dir} ({report.get('model', 'one model kind')}): each fold's "
        "int8 calibrated on its training images only, scored through the service's pipeline.",
        "date": datetime.date.today().isoformat(),
        "commit": git_commit(),
        "cv": str(cv_dir),
        "cv_command": report.get("command"),
        "calibration": {"images_per_fold": calib_images, "method": method, "with_and_without_depth": True},
        "max_loss": INT8_MAX_LOSS,
    }
    if report.get("protocol") == "joint":
        body = run_joint(cv_dir, report, calib_images, method)
        return {**head, "model": report["model"], "wall_seconds": round(time.perf_counter() - t0, 1), **body}
    (kind_name, result), *rest = report["results"].items()
    if rest:
        raise SystemExit(f"{cv_dir}: one model kind per run, this one has {len(rest) + 1}")
    data, extra = run_records(report)
    splits: dict[str, Any] = {}
    for split in ("object", "image"):
        if split not in result:
            continue
        folds = []
        for fold in result[split]["folds"]:
            f = fold["fold"]
            ckpt = cv_dir / kind_name.replace("/", "_") / split / f"fold{f}" / "last.pt"
            if not ckpt.is_file():
                raise SystemExit(f"{ckpt}: missing; re-run the cross-validation that wrote {cv_dir / 'cv.json'}")
            train, test = fold_records(data, extra, fold)
            _progress(f"{split} fold {f}: {len(train)} calibration candidates, {len(test)} test images")
            r = run_fold(ckpt, train, test, ckpt.parent / "onnx", calib_images, method, report["config"]["data"][0])
            _progress(
                f"{split} fold {f}: fp32 {r['fp32']['correct']}/{r['fp32']['images']}, "
                f"int8 {r['int8']['correct']}/{r['int8']['images']}"
                + (
                    f"; no depth fp32 {r['fp32_no_depth']['correct']}, int8 {r['int8_no_depth']['correct']}"
                    if "fp32_no_depth" in r
                    else ""
                )
            )
            folds.append({"fold": f, "test_ids": fold["test_ids"], **r})
        splits[split] = {"folds": folds, **summarize(folds)}
    return {**head, "model": kind_name, "wall_seconds": round(time.perf_counter() - t0, 1), **splits}


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m export.int8_cv",
        description="Cross-validate int8 against fp32 on the folds of a fine-tuned grasp-cv run "
        "(int8 calibrated on each fold's training images only).",
    )
    p.add_argument("--cv", required=True, help="output folder of a grasp-cv --mode finetune run (holds cv.json)")
    p.add_argument("--json", help="report file (default: CV/int8_cv.json)")
    p.add_argument("--calib-images", type=int, default=128, help="calibration inputs per fold (half without depth)")
    p.add_argument("--calib-method", choices=sorted(CALIBRATION_METHODS), default="minmax")
    return p


def main(args: argparse.Namespace, command: str | None = None) -> dict[str, Any]:
    cv_dir = Path(args.cv)
    if not (cv_dir / "cv.json").is_file():
        raise SystemExit(f"--cv {cv_dir}: no cv.json there")
    cmd = command or shlex.join(["python", "-m", "export.int8_cv", *sys.argv[1:]])
    report = run(cv_dir, args.calib_images, args.calib_method, command=cmd)
    out = Path(args.json) if args.json else cv_dir / "int8_cv.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    for split in ("object", "image"):
        if split in report:
            s = report[split]
            line = f"{split}-wise: fp32 {s['fp32']['grasp_accuracy']:.1%}, int8 {s['int8']['grasp_accuracy']:.1%}"
            if "fp32_no_depth" in s:
                line += (
                    f"; no depth fp32 {s['fp32_no_depth']['grasp_accuracy']:.1%}, "
                    f"int8 {s['int8_no_depth']['grasp_accuracy']:.1%}"
                )
            print(f"{line}; within {INT8_MAX_LOSS:.0%}: {s['int8_within_bound']}")
    print(f"wrote {out}")
    return report


def cli() -> None:
    main(get_args_parser().parse_args())


if __name__ == "__main__":
    cli()
