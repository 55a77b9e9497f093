"""``grasp-eval --model MODEL.onnx|default --data PATH [--json OUT] [--no-depth]``: evaluate as the service runs.

Every labelled image under ``PATH`` (Cornell, Jacquard or cornell-crops layout, detected by
:func:`training.data.sources.discover`; ``cornell:PATH`` / ``jacquard:PATH`` / ``crops:PATH`` name it)
goes through the service's own steps,
:func:`service.inputs.decode_images` (from the files' bytes),
:func:`service.inputs.prepare`, :class:`service.runtime.OnnxRuntime` at batch 1
and :func:`service.postprocess.rank`; torch is never involved.

Metrics (docs/architecture.md, "Evaluation"):

* ``grasp_accuracy``: fraction of images whose top-ranked grasp is correct
  under the rectangle metric (angle within 30 degrees and IoU > 0.25 with at
  least one positive rectangle), computed in the pixels of the original image;
* ``class_accuracy``: fraction of images with a known category among the
  model's labels whose arg-max category is right; ``null`` when there are none
  (Jacquard) or the model has no class head;
* ``ms_per_image``: mean wall time per image of decode + preprocess +
  inference + ranking (file reading excluded), batch 1, ``--threads`` onnxruntime threads;
* ``depth_used``: false with ``--no-depth``: every image is sent as RGB alone, as a
  camera without depth would send it (the model's card must say ``"depth": "optional"``);
* ``grasp_accuracy_ci95``, ``class_accuracy_ci95``: 95 % bootstrap intervals over objects
  (:mod:`training.intervals`) where the data names its objects (an ``objects.csv``); ``null`` otherwise.

``cornell-crops`` views are RGB only and already at the serving scale: they are sent without depth, and
the network sees the whole view (the crop a client asking for the whole 224 x 224 image as its region
would get) instead of the centre crop of a camera frame.

An image for which the model gives no grasp at all (a dense head where no peak
reaches the card's ``min_quality``) counts as a miss.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from export.images import find_records, read_positives
from service.arrays import F32, U8
from service.card import ModelCard
from service.depth import StoredDepth
from service.errors import BadInput
from service.geometry import is_correct
from service.inputs import check_depth_sent, decode_images
from service.preprocess import CropBox, crop_resize, normalize
from service.region import RegionBox, Roi, check_roi_allowed, parse_roi_text
from service.region_readout import prepare_input, read_out
from service.runtime import ModelLoadError, OnnxRuntime
from service.settings import DEFAULT_MODEL, Settings, bundled_model_names, resolve_model_name
from training.data.records import RGB_ONLY_SOURCES, DatasetError, GraspRecord, load_depth
from training.data.sources import parse_source
from training.intervals import format_ci, score

REPO = Path(__file__).resolve().parents[1]


#: ``--model``'s help in the offline tools that read a model as :func:`resolve_model` does
MODEL_HELP = f"MODEL.onnx (card beside it), or a bundled model's name: {', '.join(bundled_model_names())}"


def resolve_model(model: str | Path | None) -> Path:
    """Nothing -> the bundled default model; a bundled model's name (``default``, ``multi-object``) -> its file,
    as ``grasp-serve --model`` reads it; else the path given (an unknown bare name: ``ModelLoadError`` listing
    the bundled ones)."""
    if model is None:
        return DEFAULT_MODEL
    try:
        return resolve_model_name(Path(model))
    except ValueError as exc:
        raise ModelLoadError(str(exc)) from None


def trained_images(card: ModelCard, repo: Path = REPO) -> set[Path] | None:
    """The (resolved) image files of the card's training data, or None when the card does not say or its
    training data is not on this machine.

    The card's ``training.data.datasets`` (and ``mix_datasets``, the sets drawn into every batch) are the
    final run's data specs, with paths relative to the repository as the exporter writes them. Synthetic specs
    are skipped (rendered scenes, never test data).
    """
    data = card.training.get("data")
    if not isinstance(data, dict) or not data.get("datasets"):
        return None
    specs = [*data["datasets"], *(data.get("mix_datasets") or [])]
    trained: set[Path] = set()
    for spec in map(str, specs):
        kind, sep, path = spec.partition(":") if ":" in spec else ("", "", spec)
        if kind.startswith("synthetic"):
            continue
        root = repo / path  # an absolute path stays as it is
        if not root.exists():
            return None
        try:
            found = parse_source(f"{kind}{sep}{root}")
        except (ValueError, DatasetError):
            return None
        trained.update(Path(r.rgb_path).resolve() for r in found)
    return trained


def seen_in_training(card: ModelCard, records: Sequence[GraspRecord], repo: Path = REPO) -> int | None:
    """How many of ``records`` (by image file) the card's model was trained on, or None when the card does
    not say or its training data is not on this machine (:func:`trained_images`).

    An accuracy over images the model was trained on measures fit, not objects it never saw.
    """
    trained = trained_images(card, repo)
    if trained is None:
        return None
    return sum(Path(r.rgb_path).resolve() in trained for r in records)


def _inputs(record: GraspRecord, use_depth: bool = True) -> tuple[bytes, bytes | np.ndarray | None]:
    rgb = Path(record.rgb_path).read_bytes()
    if not use_depth:
        return rgb, None
    if record.depth_path is not None:
        return rgb, Path(record.depth_path).read_bytes()
    # A point cloud is not something a client sends: turn it into the depth image it would send.
    from service.imdecode import decode_rgb

    h, w = decode_rgb(rgb).shape[:2]
    return rgb, load_depth(record, (h, w))


def network_view(
    rgb: U8, depth: F32 | StoredDepth, record: GraspRecord, card: ModelCard, roi: Roi | None = None
) -> tuple[F32, CropBox | RegionBox]:
    """The service's preprocessing of one image (:func:`service.region_readout.prepare_input`); a view already at
    the serving scale is seen whole when no ``roi`` is asked for."""
    if record.source in RGB_ONLY_SOURCES and roi is None:
        spec = card.spec()
        box = CropBox(0, 0, min(rgb.shape[:2]), spec.input_size)
        return normalize(crop_resize(rgb, depth, box, spec), spec), box
    return prepare_input(rgb, depth, card, roi)


def has_object_ids(records: Sequence[GraspRecord]) -> bool:
    """Whether the records name their objects (some object has several images), so intervals can be over objects."""
    return any(r.object_id != r.image_id for r in records)


def evaluate(
    runtime: OnnxRuntime,
    records: list[GraspRecord],
    progress: bool = True,
    warmup: int = 2,
    use_depth: bool = True,
    roi: Roi | None = None,
) -> dict[str, Any]:
    """Run every record through the service's pipeline; returns the summary dict (module docstring).

    ``use_depth=False`` leaves depth out of every request; raises :class:`service.errors.BadInput`
    (the service's own refusal) when the model's card requires depth. ``roi``: every image seen through that
    region or the whole frame (``"regions": true`` cards only), as the service does with ``roi``.
    """
    card: ModelCard = runtime.card
    check_depth_sent(card, use_depth)
    if any(r.source in RGB_ONLY_SOURCES for r in records):
        check_depth_sent(card, False)  # those views have no depth to send
    check_roi_allowed(roi, card.name, card.version, card.regions)
    labelled = [(r, read_positives(r)) for r in records]
    unlabelled = [r.image_id for r, g in labelled if len(g) == 0]
    labelled = [(r, g) for r, g in labelled if len(g) > 0]
    if not labelled:
        raise DatasetError("no image under the data path has a positive grasp rectangle")
    runtime.warmup((1,) * warmup)
    per_image: list[dict[str, Any]] = []
    times: list[float] = []
    labels = set(card.categories)
    for rec, gt in tqdm(labelled, desc="grasp-eval", unit="img", disable=not progress):
        rgb_b, depth_b = _inputs(rec, use_depth and rec.source not in RGB_ONLY_SOURCES)
        t0 = time.perf_counter()
        rgb, depth = decode_images(rgb_b, depth_b)
        x, box = network_view(rgb, depth, rec, card, roi)
        out = runtime.predict(x[None])
        res = read_out({k: v[0] for k, v in out.items()}, box, card, top_k=1)
        params, scores, cats = res.params, res.scores, res.categories
        times.append(time.perf_counter() - t0)
        found = len(params) > 0  # a dense head may find no peak: a miss
        row: dict[str, Any] = {
            "image": rec.image_id,
            "source": rec.source,
            "object_id": rec.object_id,
            "correct": found and is_correct(params[0], gt),
            "top_grasp": [round(float(v), 3) for v in params[0]] if found else None,
            "score": float(scores[0]) if found else None,
        }
        if cats and rec.category in labels:
            row["category"] = rec.category
            row["predicted_category"] = cats[0][0]
            if res.grasp_categories:  # the top grasp's own category (a per-pixel category map)
                row["grasp_category"] = res.grasp_categories[0][0]
        per_image.append(row)
    correct = np.array([r["correct"] for r in per_image])
    classed = [r for r in per_image if "category" in r]
    class_acc = float(np.mean([r["category"] == r["predicted_category"] for r in classed])) if classed else None
    ms = np.asarray(times) * 1000.0
    grasp_ci = class_ci = None
    if has_object_ids(records):
        objects = ["/".join((r["source"], str(r["object_id"]))) for r in per_image]
        grasp_ci = score(list(correct), objects)["ci95"]
        cls = [r["category"] == r["predicted_category"] if "category" in r else None for r in per_image]
        class_ci = score(cls, objects)["ci95"] if classed else None
    return {
        "images": len(per_image),
        "grasp_accuracy": float(correct.mean()),
        "grasp_accuracy_ci95": grasp_ci,
        "class_accuracy": class_acc,
        "class_accuracy_ci95": class_ci,
        "objects": len({(r["source"], r["object_id"]) for r in per_image}),
        "ms_per_image": float(ms.mean()),
        "ms_per_image_p50": float(np.percentile(ms, 50)),
        "ms_per_image_p90": float(np.percentile(ms, 90)),
        "depth_used": use_depth and not all(r.source in RGB_ONLY_SOURCES for r in records),
        "roi": None if roi is None else roi.text(),
        "no_grasp_images": sum(r["top_grasp"] is None for r in per_image),
        "class_images": len(classed),
        "unlabelled_skipped": unlabelled,
        "model": {"name": card.name, "version": card.version, "precision": card.onnx.precision},
        "per_image": per_image,
    }


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="grasp-eval",
        description="Evaluate an exported model through the service's runtime (rectangle metric, top grasp).",
    )
    p.add_argument(
        "--model",
        default="default",
        help=MODEL_HELP,
    )
    p.add_argument("--data", required=True, help="dataset folder, Cornell, Jacquard or cornell-crops layout (detected)")
    p.add_argument("--json", help="write the summary (and per-image results) to this JSON file")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--no-depth",
        action="store_true",
        help='leave depth out of every image, as a camera without depth would (the card must say "depth": "optional")',
    )
    p.add_argument(
        "--roi",
        type=roi_arg,
        default=None,
        help='where to look in every image: full (the whole frame) or x,y,width,height (the card must say "regions": '
        "true); default: the centred crop",
    )
    return p


def main(args: argparse.Namespace) -> int:
    path = resolve_model(args.model)
    try:
        runtime = OnnxRuntime(path, Settings(intra_op_threads=args.threads))
        records = find_records(args.data)
        summary = evaluate(runtime, records, progress=not args.no_progress, use_depth=not args.no_depth, roi=args.roi)
    except BadInput as exc:
        flag = "--roi" if exc.message.startswith("roi") else "--no-depth"
        print(f"grasp-eval: error: {flag}: {exc.message} ({path.with_suffix('.json')})", file=sys.stderr)
        return 1
    except (ModelLoadError, DatasetError) as exc:
        print(f"grasp-eval: error: {exc}", file=sys.stderr)
        return 1
    summary["data"] = str(args.data)
    summary["model"]["path"] = str(path)
    summary["seen_in_training"] = seen = seen_in_training(runtime.card, records)
    if seen:
        print(
            f"grasp-eval: warning: the model was trained on {seen} of these {summary['images']} images "
            "(its card's training data): this accuracy is not on unseen objects",
            file=sys.stderr,
        )
    ca = summary["class_accuracy"]
    ca_text = "n/a" if ca is None else f"{format_ci(ca, summary['class_accuracy_ci95'])} of {summary['class_images']}"
    print(
        f"{summary['model']['name']} {summary['model']['version']} ({summary['model']['precision']}) on {args.data}: "
        f"{summary['images']} images{'' if summary['depth_used'] else ' (no depth)'}, "
        f"grasp accuracy {format_ci(summary['grasp_accuracy'], summary['grasp_accuracy_ci95'])}, "
        f"class accuracy {ca_text}, "
        f"{summary['ms_per_image']:.1f} ms/image"
    )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
    return 0


def roi_arg(value: str) -> Roi:
    """``--roi`` (argparse type): ``full`` or ``x,y,width,height``."""
    try:
        return parse_roi_text(value)
    except BadInput as exc:
        raise argparse.ArgumentTypeError(exc.message) from None


def cli() -> None:
    sys.exit(main(get_args_parser().parse_args()))


if __name__ == "__main__":
    cli()
