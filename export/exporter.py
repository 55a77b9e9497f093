"""``grasp-export CHECKPOINT --out MODEL.onnx [--int8 --calib PATH]``: checkpoint -> ONNX + model card, verified.

Steps:

1. rebuild the model from the checkpoint alone
   (:func:`training.models.load_checkpoint`, ``weights_only=True``);
2. export fp32 ONNX (opset 18, dynamic batch axis; a dense model also dynamic height and width, so the
   card says ``regions: true`` and names the ``class_map`` output) and run onnx's checker;
3. parity: on real images (``--parity-data``, else the checkpoint's
   training datasets) preprocessed exactly as the service does, every raw
   onnxruntime output must be within ``1e-3 + 1e-3 * |torch|`` of torch's, or
   the export fails and nothing is left at ``--out``; a model with dynamic height and width is also
   checked on whole frames at 1.5 x 2 times its input side (336 x 448 for 224: a 640 x 480 frame at the
   default crop's scale);
4. with ``--int8``: static QDQ int8 calibrated on the images under ``--calib``
   (same preprocessing); its top-ranked grasp must match the fp32 model's
   under the rectangle metric on at least 80 % of the parity images, or the export fails;
5. write ``MODEL.json`` beside ``MODEL.onnx`` (:class:`service.card.ModelCard`).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from export.images import find_records, frame_inputs, network_inputs
from export.onnx_export import DEFAULT_OPSET, SIZE_MULTIPLE, ExportError, export_onnx
from export.ort_session import make_session, run_batched
from export.parity import INT8_MIN_AGREEMENT, fp32_parity, top_grasp_agreement, torch_outputs
from export.quantize import CALIBRATION_METHODS, quantize_int8
from service.card import ModelCard, OnnxInfo, card_path_for, save_card
from service.preprocess import PreprocessSpec
from training.data.records import DatasetError
from training.models import sha256_of

__all__ = ["export_checkpoint", "sha256_of"]


def jsonable(value: Any) -> Any:
    """Checkpoint metadata -> plain JSON values (tensors and numpy become lists and numbers)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return str(value)


def portable(value: Any, repo: Path | None = None) -> Any:
    """``value`` with this machine's absolute paths made relative to the repository (``../shared/...``).

    A card travels with its model to other machines: it names data by relative path or name only.
    """
    repo = (repo or Path(__file__).resolve().parents[1]).resolve()
    if isinstance(value, dict):
        return {k: portable(v, repo) for k, v in value.items()}
    if isinstance(value, list):
        return [portable(v, repo) for v in value]
    if isinstance(value, str):
        for root, rel in ((str(repo) + "/", ""), (str(repo.parent) + "/", "../")):
            value = value.replace(root, rel)
        return value
    return value


def depth_requirement(ckpt: dict[str, Any]) -> Literal["required", "optional"]:
    """``"optional"`` for a model trained to work without depth (depth dropout, or RGB-only views), else
    ``"required"``."""
    train = ckpt.get("train") or {}
    data = " ".join(checkpoint_datasets(ckpt))
    if float(train.get("depth_dropout") or 0.0) > 0 or "crops:" in data:
        return "optional"
    return "required"


def spec_of(ckpt: dict[str, Any]) -> PreprocessSpec:
    """The checkpoint's preprocessing; older checkpoints without one get the default for their config."""
    if ckpt.get("preprocess"):
        return PreprocessSpec.from_dict(ckpt["preprocess"])
    cfg = ckpt["config"]
    return PreprocessSpec.for_layout(cfg.get("layout", "rgd"), input_size=int(cfg.get("input_size", 224)))


def checkpoint_datasets(ckpt: dict[str, Any]) -> list[str]:
    """Dataset paths a checkpoint was trained on (``data.datasets``: specs ``[kind:]PATH``), as written."""
    data = ckpt.get("data") or {}
    out: list[str] = []
    for d in data.get("datasets") or []:
        if isinstance(d, dict):
            d = d.get("path") or d.get("spec") or ""
        out.append(str(d))
    return [d for d in out if d]


def _path_of_spec(spec: str) -> Path:
    # "cornell:../shared/data/cornell", "crops[560]:PATH" or a bare path.
    head, sep, tail = spec.partition(":")
    if sep and re.fullmatch(r"[a-z]+(\[\d+\])?", head) and not Path(spec).exists():
        return Path(tail)
    return Path(spec)


def parity_records(ckpt: dict[str, Any], parity_data: str | None) -> list[Any]:
    """Records to check parity on: ``--parity-data``, else the first existing dataset the checkpoint names."""
    candidates = [parity_data] if parity_data else checkpoint_datasets(ckpt)
    for c in candidates:
        p = _path_of_spec(c)
        if p.exists():
            return find_records(p)
    raise ExportError(
        "parity needs real images: pass --parity-data PATH (no dataset named by the checkpoint exists here: "
        f"{candidates or 'none recorded'})"
    )


def build_card(
    ckpt: dict[str, Any],
    spec: PreprocessSpec,
    onnx_info: OnnxInfo,
    name: str,
    version: str,
    description: str,
    parity: dict[str, Any],
    cross_validation: dict[str, Any] | None,
    regions: bool = False,
) -> ModelCard:
    cfg = ckpt["config"]
    categories = [str(c) for c in ckpt.get("categories") or []]
    if int(cfg.get("num_classes", 0)) != len(categories):
        raise ExportError(f"checkpoint has num_classes={cfg.get('num_classes')} but {len(categories)} category labels")
    data = jsonable(ckpt.get("data") or {})
    training = portable(
        {
            "config": jsonable(cfg),
            "epoch": jsonable(ckpt.get("epoch")),
            "datasets": data.get("datasets", []),
            "command": data.get("command"),
            "data": data,
            "train": jsonable(ckpt.get("train") or {}),
            "metrics": jsonable(ckpt.get("metrics") or {}),
        }
    )
    evaluation: dict[str, Any] = {}
    cv = cross_validation if cross_validation is not None else (ckpt.get("metrics") or {}).get("cross_validation")
    if cv:
        evaluation["cross_validation"] = portable(jsonable(cv))
    return ModelCard(
        name=name,
        version=version,
        description=description,
        backbone=str(cfg["backbone"]),
        head=str(cfg["head"]),
        grid=int(cfg["grid"]) if cfg["head"] == "multigrasp" else None,
        depth=depth_requirement(ckpt),
        categories=categories,
        regions=regions,
        preprocess=spec.to_dict(),
        onnx=onnx_info,
        training=training,
        evaluation=evaluation,
        parity=portable(jsonable(parity)),
        created=dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
    ).check()


def export_checkpoint(
    checkpoint: str | Path,
    out: str | Path,
    *,
    int8: bool = False,
    calib: str | Path | None = None,
    calib_inputs: npt.NDArray[np.float32] | None = None,
    parity_data: str | None = None,
    parity_images: int = 32,
    calib_images: int = 256,
    calib_method: str = "minmax",
    opset: int = DEFAULT_OPSET,
    name: str | None = None,
    version: str | None = None,
    description: str = "",
    cross_validation: dict[str, Any] | None = None,
    log: Any = print,
) -> ModelCard:
    """Export ``checkpoint`` to ``out`` (+ its card) and verify it; raises :class:`ExportError` on any failed check.

    Nothing is left at ``out`` or its card path when a check fails. int8 calibrates on the images under
    ``calib`` (centre crops with their depth), or on ``calib_inputs`` ``(N, C, S, S)``, network inputs
    prepared by the caller (e.g. :func:`export.int8_cv.calibration_inputs`, with and without depth).
    """
    from training.models import ModelConfig, load_checkpoint

    out = Path(out)
    if out.suffix != ".onnx":
        raise ExportError(f"--out must name a .onnx file, got {out}")
    if int8 and not calib and calib_inputs is None:
        raise ExportError("--int8 needs --calib PATH (real images to calibrate on)")
    t0 = time.perf_counter()
    model, ckpt = load_checkpoint(checkpoint)
    cfg = ModelConfig.from_dict(ckpt["config"], pretrained=False)
    spec = spec_of(ckpt)
    if spec.input_size != cfg.input_size or spec.channels != cfg.in_channels:
        raise ExportError(
            f"checkpoint preprocess ({spec.input_size} px, {spec.channels} channels) does not match its model config "
            f"({cfg.input_size} px, {cfg.in_channels} channels)"
        )
    records = parity_records(ckpt, parity_data)
    x = network_inputs(records, spec, limit=parity_images)
    log(f"parity on {len(x)} real images ({len(records)} found)")
    reference = torch_outputs(model, x)

    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="grasp-export-", dir=out.parent) as tmp:
        fp32_path = Path(tmp) / "fp32.onnx"
        regions = cfg.head == "dense" and cfg.input_size % SIZE_MULTIPLE == 0
        info = export_onnx(model, cfg.in_channels, cfg.input_size, fp32_path, opset=opset, dynamic_size=regions)
        shape = "dynamic batch, height and width" if regions else "dynamic batch"
        log(f"exported fp32 ONNX (opset {info.opset}, {shape}) in {time.perf_counter() - t0:.1f} s; checker passed")
        fp32_out = run_batched(make_session(fp32_path), x)
        report = fp32_parity(fp32_out, reference)
        report["images"] = len(x)
        report["top_grasp"] = top_grasp_agreement(fp32_out, reference, cfg.head, cfg.input_size, info.class_output)
        if not report["ok"]:
            raise ExportError(f"onnxruntime and torch disagree beyond the tolerance: {json.dumps(report)}")
        diffs = ", ".join(f"{k} {v['max_abs_diff']:.2e}" for k, v in report["outputs"].items())
        log(f"fp32 parity ok: max |ort - torch| {diffs} (tolerance {report['atol']} + {report['rtol']} |torch|)")
        parity: dict[str, Any] = {"fp32_vs_torch": report}
        if regions:
            parity["fp32_vs_torch_frames"] = frame_parity(model, fp32_path, records, spec, parity_images, log)
        final = fp32_path
        if int8:
            if calib_inputs is not None:
                cx = calib_inputs
            else:
                assert calib is not None
                cx = network_inputs(find_records(calib), spec, limit=calib_images)
            int8_path = Path(tmp) / "int8.onnx"
            t1 = time.perf_counter()
            quantize_int8(fp32_path, int8_path, cx, input_name=info.input, method=calib_method)
            log(f"int8 QDQ quantised on {len(cx)} calibration images in {time.perf_counter() - t1:.1f} s")
            int8_out = run_batched(make_session(int8_path), x)
            agree = top_grasp_agreement(int8_out, fp32_out, cfg.head, cfg.input_size, info.class_output)
            agree["min_agreement"] = INT8_MIN_AGREEMENT
            agree["calibration"] = {
                "path": str(calib) if calib else "network inputs given by the caller",
                "images": len(cx),
                "method": calib_method,
            }
            parity["int8_vs_fp32"] = agree
            log(
                f"int8 top grasp matches fp32 on {agree['top_grasp_agreement']:.1%} of {agree['images']} images "
                f"(median centre shift {agree['median_centre_px']:.2f} px, angle {agree['median_angle_deg']:.2f} deg)"
            )
            if agree["top_grasp_agreement"] < INT8_MIN_AGREEMENT:
                raise ExportError(
                    f"int8 top grasp agrees with fp32 on {agree['top_grasp_agreement']:.1%} of images, "
                    f"below {INT8_MIN_AGREEMENT:.0%}: {json.dumps(agree)}"
                )
            info = info.model_copy(update={"precision": "int8"})
            final = int8_path
        shutil.move(str(final), out)
    info = info.model_copy(update={"file": out.name, "sha256": sha256_of(out)})
    card = build_card(
        ckpt,
        spec,
        info,
        name=name or Path(checkpoint).stem,
        version=version or f"{dt.datetime.now(dt.UTC):%Y%m%d}-epoch{ckpt.get('epoch', 0)}",
        description=description,
        parity=parity,
        cross_validation=cross_validation,
        regions=regions,
    )
    save_card(card, card_path_for(out))
    log(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB) and {card_path_for(out)}")
    return card


def frame_parity(
    model: Any, onnx_path: Path, records: list[Any], spec: PreprocessSpec, images: int, log: Any
) -> dict[str, Any]:
    """fp32 parity of a dynamic-size model on whole frames at 1.5 x 2 times its input side (module docstring);
    raises :class:`ExportError` beyond the tolerance."""
    h, w = spec.input_size * 3 // 2, spec.input_size * 2
    fx = frame_inputs(records, spec, h, w, limit=min(images, 8))
    report = fp32_parity(run_batched(make_session(onnx_path), fx), torch_outputs(model, fx))
    report.update(images=len(fx), height=h, width=w)
    if not report["ok"]:
        raise ExportError(f"onnxruntime and torch disagree on {h} x {w} frames: {json.dumps(report)}")
    diffs = ", ".join(f"{k} {v['max_abs_diff']:.2e}" for k, v in report["outputs"].items())
    log(f"fp32 parity ok on {len(fx)} whole frames at {h} x {w}: max |ort - torch| {diffs}")
    return report


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="grasp-export", description="Export a checkpoint to ONNX with its model card, verified against torch."
    )
    p.add_argument("checkpoint", help="checkpoint written by grasp-train (.pt)")
    p.add_argument("--out", required=True, help="MODEL.onnx to write (MODEL.json is written beside it)")
    p.add_argument("--int8", action="store_true", help="static int8 (QDQ) quantisation; needs --calib")
    p.add_argument("--calib", help="dataset folder (Cornell or Jacquard layout) with real images to calibrate int8 on")
    p.add_argument("--calib-images", type=int, default=256, help="at most this many calibration images")
    p.add_argument("--calib-method", choices=sorted(CALIBRATION_METHODS), default="minmax")
    p.add_argument("--parity-data", help="dataset folder for the parity check (default: the checkpoint's data)")
    p.add_argument("--parity-images", type=int, default=32, help="images used in the parity check")
    p.add_argument("--opset", type=int, default=DEFAULT_OPSET, help="ONNX opset (17 or newer)")
    p.add_argument("--name", help="model name on the card (default: the checkpoint's file name)")
    p.add_argument("--version", help="model version on the card (default: date and epoch)")
    p.add_argument("--description", default="", help="free text for the card")
    p.add_argument("--cv", help="JSON file of cross-validation results (from grasp-cv --json) to record on the card")
    return p


def main(args: argparse.Namespace) -> int:
    cv = json.loads(Path(args.cv).read_text()) if args.cv else None
    try:
        export_checkpoint(
            args.checkpoint,
            args.out,
            int8=args.int8,
            calib=args.calib,
            parity_data=args.parity_data,
            parity_images=args.parity_images,
            calib_images=args.calib_images,
            calib_method=args.calib_method,
            opset=args.opset,
            name=args.name,
            version=args.version,
            description=args.description,
            cross_validation=cv,
        )
    except (ExportError, DatasetError) as exc:
        print(f"grasp-export: error: {exc}", file=sys.stderr)
        return 1
    return 0


def cli() -> None:
    sys.exit(main(get_args_parser().parse_args()))


if __name__ == "__main__":
    cli()
