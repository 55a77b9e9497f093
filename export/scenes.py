"""``grasp-scenes``: development analogues of the held-out scene sets, built and scored (docs/accuracy.md).

* ``grasp-scenes build [--out scenes] [--sets offcentre pairs] [--seed 0] ...``: writes ``OUT/offcentre``
  (the ``cornell/`` frames with their depth, the object moved off-centre on a wider table, outside the
  paper's centred crop) and ``OUT/pairs`` (two ``cornell-crops`` views of different objects side by side,
  RGB only), each with ``scenes.json`` (:mod:`export.scenes_build`). Deterministic for a seed.
* ``grasp-scenes score SET --model MODEL.onnx|default [--roi full|crop|x,y,w,h] [--top-k 5] [--fold F]
  [--json OUT]``: runs the model through the service's own steps on every frame of the set (or of one
  object-wise fold) and prints top grasp correct, objects found among the top ``k`` and the categories the
  correct grasps name, each with a 95 % bootstrap interval over objects (:mod:`export.scenes_score`).
"""

from __future__ import annotations

import argparse
import datetime
import json
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

from export.eval import MODEL_HELP, REPO, resolve_model, trained_images
from export.scenes_build import KINDS, BuildConfig, build
from export.scenes_score import RuntimeDetector, in_fold, load_scenes, pooled, score_rows, seen_objects
from service.errors import BadInput
from service.region import Roi, parse_roi_text
from service.runtime import ModelLoadError, OnnxRuntime
from service.settings import Settings
from training.data.records import DatasetError


def size_arg(value: str) -> tuple[int, int]:
    """``WxH`` (argparse type)."""
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 1280x480, got {value!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"width and height must be > 0, got {value!r}")
    return w, h


def roi_choice(value: str) -> Roi | None:
    """``--roi``: ``full``, ``crop`` (the default centred crop: no roi sent) or ``x,y,width,height``."""
    if value.strip().lower() == "crop":
        return None
    try:
        return parse_roi_text(value)
    except BadInput as exc:
        raise argparse.ArgumentTypeError(f"{exc.message} (or crop: the default centred crop)") from None


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="grasp-scenes", description=__doc__.split("\n\n")[0].strip("`: "))
    sub = p.add_subparsers(dest="command", required=True)
    b = sub.add_parser("build", help="write the development sets")
    b.add_argument("--out", default="scenes", help="folder to write OUT/offcentre and OUT/pairs into")
    b.add_argument("--cornell", default="../shared/data/cornell", help="the cornell/ folder (RGB-D frames)")
    b.add_argument("--crops", default="../shared/data/cornell-crops", help="the cornell-crops/ folder")
    b.add_argument("--sets", nargs="+", choices=KINDS, default=list(KINDS), help="which sets to write")
    b.add_argument("--seed", type=int, default=0, help="offsets, pairings and views")
    b.add_argument(
        "--canvas",
        type=size_arg,
        default=(1280, 480),
        help="offcentre frame size WxH (default 1280x480: the 480 px height keeps the default crop's scale)",
    )
    b.add_argument(
        "--pair-canvas",
        type=size_arg,
        default=(448, 336),
        help="pairs frame size WxH (default 448x336: the 224 px views are then seen 1:1)",
    )
    b.add_argument("--background", type=int, default=0, help="pairs background grey level 0-255")
    b.add_argument("--folds", type=int, default=5, help="object-wise folds recorded per object")
    b.add_argument("--fold-seed", type=int, default=0, help="grasp-cv's --seed: the same Cornell object folds")
    b.add_argument("--limit", type=int, default=None, help="at most this many frames per set, spread evenly")

    s = sub.add_parser("score", help="score a model on one set")
    s.add_argument("set", help="a set folder written by grasp-scenes build (OUT/offcentre or OUT/pairs)")
    s.add_argument(
        "--model",
        default="default",
        help=MODEL_HELP,
    )
    s.add_argument(
        "--roi",
        type=roi_choice,
        default=Roi.whole(),
        help="full (default: the whole frame), crop (the default centred crop, for a model that cannot see "
        "regions) or x,y,width,height",
    )
    s.add_argument("--top-k", type=int, default=5, help="grasps per frame that may find an object")
    s.add_argument("--fold", type=int, default=None, help="score only the objects of this object-wise fold")
    s.add_argument(
        "--fold-models",
        nargs="+",
        default=None,
        metavar="MODEL.onnx",
        help="one model per fold (a cross-validation's, fold 0 first): each scores only its own fold's frames, "
        "the metrics pooled over every fold (instead of --model / --fold)",
    )
    s.add_argument("--no-depth", action="store_true", help="send every frame as RGB alone")
    s.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    s.add_argument("--bootstrap", type=int, default=2000, help="bootstrap resamples for the 95 %% intervals")
    s.add_argument("--json", help="write the summary (and per-frame results) to this JSON file")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument("--note", help="the report's one-sentence note (default: one that names model, set and roi)")
    return p


def _commit() -> str:
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True)
    return head.stdout.strip() or "unknown"


def _shown(path: Path) -> str:
    """A path inside the repository relative to it (no machine's absolute path in a filed result)."""
    try:
        return str(path.resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def run_score(args: argparse.Namespace, command: str) -> dict[str, Any]:
    """``grasp-scenes score``: the report (raises BadInput, ModelLoadError or DatasetError)."""
    manifest, frames = load_scenes(args.set)
    folds = int(manifest["folds"])
    if args.fold is not None and not 0 <= args.fold < folds:
        raise DatasetError(f"--fold must be in 0..{folds - 1} (the set's folds), got {args.fold}")
    fold_models = getattr(args, "fold_models", None)
    if fold_models is not None and (args.fold is not None or len(fold_models) != folds):
        raise DatasetError(
            f"--fold-models takes one model per fold of the set ({folds}), got {len(fold_models)}"
            + (" (and not with --fold)" if args.fold is not None else "")
        )
    # (fold, model) pairs: one model on the frames of --fold (or all), or each fold's model on its own frames.
    runs = [(args.fold, args.model)] if fold_models is None else list(enumerate(fold_models))
    rows: list[dict[str, Any]] = []
    times: list[float] = []
    seen: int | None = 0
    cards = []
    for fold, model in runs:
        fold_frames = in_fold(frames, fold)
        if fold_models is not None and not fold_frames:
            continue  # a set cut short (--limit) may leave a fold without frames: nothing for its model to score
        path = resolve_model(model)
        runtime = OnnxRuntime(path, Settings(intra_op_threads=args.threads))
        card = runtime.card
        cards.append((card, path))
        detect = RuntimeDetector(runtime, args.roi, args.top_k, use_depth=not args.no_depth)
        runtime.warmup((1, 1))
        rows += score_rows(fold_frames, detect, card.categories, args.top_k, progress=not args.no_progress)
        times += detect.times
        s = seen_objects(fold_frames, trained_images(card))
        seen = None if s is None or seen is None else seen + s
    if not cards:
        raise DatasetError("no frame to score (an empty set)")
    card, path = cards[0]
    body = pooled(rows, card.onnx.class_map_output is not None, args.bootstrap)
    roi_text = "crop" if args.roi is None else args.roi.text()
    fold_text = "" if args.fold is None else f", fold {args.fold}"
    if fold_models is not None:
        fold_text = f", each of {folds} folds by its own model"
    return {
        "command": command,
        "note": args.note
        or (
            f"{card.name} {card.version} on the {manifest['kind']} development set{fold_text} (roi {roi_text}, "
            f"top {args.top_k}): top grasp correct, objects found, grasp categories."
        ),
        "date": datetime.date.today().isoformat(),
        "commit": _commit(),
        "set": str(args.set),
        "kind": manifest["kind"],
        "manifest_command": manifest.get("command", ""),
        "model": {"name": card.name, "version": card.version, "path": _shown(path), "regions": card.regions},
        **({"fold_models": [_shown(resolve_model(m)) for m in fold_models]} if fold_models is not None else {}),
        "roi": roi_text,
        "top_k": args.top_k,
        "fold": args.fold,
        "folds": manifest["folds"],
        "depth_used": not args.no_depth and any(f.depth is not None for f in frames),
        "seen_in_training": seen,
        "ms_per_frame": round(1000 * sum(times) / max(1, len(times)), 2),
        "grasp_accuracy": body["metrics"]["top_grasp_accuracy"]["value"],  # grasp-eval's key, the same metric
        **body,
    }


def _fmt(metric: dict[str, Any] | None) -> str:
    if metric is None or metric["value"] is None:
        return "n/a"
    ci = metric["ci95"]
    return f"{metric['value']:.1%} [{ci[0]:.1%}, {ci[1]:.1%}] of {metric['n']}"


def main(args: argparse.Namespace, argv: list[str] | None = None) -> int:
    command = "grasp-scenes " + shlex.join(sys.argv[1:] if argv is None else argv)
    if args.command == "build":
        cfg = BuildConfig(
            out=args.out,
            cornell=args.cornell,
            crops=args.crops,
            kinds=tuple(args.sets),
            seed=args.seed,
            canvas=args.canvas,
            pair_canvas=args.pair_canvas,
            background=args.background,
            folds=args.folds,
            fold_seed=args.fold_seed,
            limit=args.limit,
        )
        try:
            written = build(cfg, command)
        except (DatasetError, ValueError, OSError) as exc:
            print(f"grasp-scenes: error: {exc}", file=sys.stderr)
            return 1
        for kind, folder in written.items():
            n = len(json.loads((folder / "scenes.json").read_text())["frames"])
            print(f"{kind}: {n} frames in {folder}")
        return 0
    try:
        report = run_score(args, command)
    except BadInput as exc:
        print(f"grasp-scenes: error: {exc.message}", file=sys.stderr)
        return 1
    except (ModelLoadError, DatasetError) as exc:
        print(f"grasp-scenes: error: {exc}", file=sys.stderr)
        return 1
    seen = report["seen_in_training"]
    if seen:
        print(
            f"grasp-scenes: warning: the model was trained on the source images of {seen} of these "
            f"{report['objects']} objects (its card's training data): this is not a score on unseen objects",
            file=sys.stderr,
        )
    m = report["metrics"]
    fold = "" if report["fold"] is None else f" fold {report['fold']}"
    print(
        f"{report['model']['name']} {report['model']['version']} on {report['kind']}{fold} (roi {report['roi']}): "
        f"{report['frames']} frames, {report['objects']} objects ({report['distinct_objects']} distinct); "
        f"top grasp correct {_fmt(m['top_grasp_accuracy'])}; objects found in top {report['top_k']} "
        f"{_fmt(m['objects_found'])}; grasp category right {_fmt(m['grasp_category_accuracy'])}; "
        f"{report['ms_per_frame']:.1f} ms/frame"
    )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
    return 0


def cli(argv: list[str] | None = None) -> None:
    sys.exit(main(get_args_parser().parse_args(argv), argv))


if __name__ == "__main__":
    cli()
