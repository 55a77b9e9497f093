"""``grasp-detect RGB [DEPTH] [--model ...] [--out overlay.png]``: one image through the service's pipeline.

DEPTH may be left out when the model's card says ``"depth": "optional"`` (the
model then runs on an empty depth channel). Prints the ranked grasps (possibly
none, for a dense head) (image pixels; ``theta`` in degrees, the closing
direction against the image x axis, y down) and the category probabilities,
and draws the grasps on the RGB image with :func:`service.draw.draw_grasps`:
the best grasp thick, on top and with a centre dot, the others faint.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from export.eval import MODEL_HELP, resolve_model, roi_arg
from service.draw import draw_grasps
from service.errors import ServiceError
from service.geometry import params_to_corners
from service.inputs import check_depth_sent, decode_images
from service.region import Roi
from service.region_readout import prepare_input, read_out
from service.runtime import ModelLoadError, OnnxRuntime
from service.settings import Settings


def detect(
    runtime: OnnxRuntime,
    rgb_bytes: bytes,
    depth_bytes: bytes | None,
    top_k: int = 5,
    depth_scale: float | None = None,
    roi: Roi | None = None,
) -> dict[str, Any]:
    """``{"grasps": [{x, y, theta, width, height, score, corners}], "categories": [{label, score}],
    "depth_used": bool, "rgb": array}``; ``depth_bytes=None`` for RGB alone (a depth-optional model).
    ``roi``: a region or the whole frame (the model's card must say ``"regions": true``); each grasp then has
    its ``category`` where the model has a per-pixel category map."""
    check_depth_sent(runtime.card, depth_bytes is not None)
    rgb, depth = decode_images(rgb_bytes, depth_bytes, depth_scale)
    x, box = prepare_input(rgb, depth, runtime.card, roi)
    out = runtime.predict(x[None])
    res = read_out({k: v[0] for k, v in out.items()}, box, runtime.card, top_k=top_k)
    params, scores, cats = res.params, res.scores, res.categories
    corners = params_to_corners(params)
    grasps = [
        {
            "x": float(p[0]),
            "y": float(p[1]),
            "theta": float(p[2]),
            "height": float(p[3]),
            "width": float(p[4]),
            "score": float(s),
            "corners": c.round(2).tolist(),
        }
        for p, s, c in zip(params, scores, corners, strict=True)
    ]
    for g, gc in zip(grasps, res.grasp_categories or (), strict=False):
        g["category"] = {"label": gc[0], "score": gc[1]}
    return {
        "grasps": grasps,
        "categories": [{"label": lab, "score": p} for lab, p in cats],
        "depth_used": depth_bytes is not None,
        "rgb": rgb,
    }


def overlay(result: dict[str, Any]) -> np.ndarray:
    """The RGB image with the result's grasps drawn (best one standing out)."""
    corners = np.array([g["corners"] for g in result["grasps"]], dtype=np.float64).reshape(-1, 4, 2)
    scores = np.array([g["score"] for g in result["grasps"]], dtype=np.float64)
    return draw_grasps(result["rgb"], corners, scores, best_first=True)


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="grasp-detect", description="Detect grasps in one RGB-D image and draw them.")
    p.add_argument("rgb", help="RGB image (PNG/JPEG, 8-bit)")
    p.add_argument(
        "depth",
        nargs="?",
        default=None,
        help="depth image (16-bit PNG in mm, float32 TIFF in m, or .npy); may be left out when the model's card "
        'says "depth": "optional"',
    )
    p.add_argument(
        "--model",
        default="default",
        help=MODEL_HELP,
    )
    p.add_argument("--out", help="write the overlay PNG here")
    p.add_argument("--top-k", type=int, default=5, help="grasps to print and draw")
    p.add_argument("--depth-scale", type=float, default=None, help="metres per stored depth unit")
    p.add_argument(
        "--roi",
        type=roi_arg,
        default=None,
        help="where to look: full (the whole frame) or x,y,width,height; default: the centred crop",
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    return p


def main(args: argparse.Namespace) -> int:
    if args.top_k < 1:
        print("grasp-detect: error: --top-k must be at least 1", file=sys.stderr)
        return 2
    try:
        runtime = OnnxRuntime(resolve_model(args.model), Settings(intra_op_threads=args.threads))
        depth = None if args.depth is None else Path(args.depth).read_bytes()
        result = detect(runtime, Path(args.rgb).read_bytes(), depth, args.top_k, args.depth_scale, args.roi)
    except (ModelLoadError, ServiceError, OSError) as exc:
        print(f"grasp-detect: error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if k != "rgb"}, indent=2))
    else:
        card = runtime.card
        without = "" if result["depth_used"] else " (no depth)"
        print(f"model {card.name} {card.version} ({card.onnx.precision}); {args.rgb}{without}")
        print(f"{'rank':>4} {'score':>6} {'x':>7} {'y':>7} {'theta':>7} {'width':>7} {'height':>7}")
        for i, g in enumerate(result["grasps"], start=1):
            print(
                f"{i:>4} {g['score']:>6.3f} {g['x']:>7.1f} {g['y']:>7.1f} {np.rad2deg(g['theta']):>6.1f}° "
                f"{g['width']:>7.1f} {g['height']:>7.1f}"
                + (f" {g['category']['label']} {g['category']['score']:.2f}" if "category" in g else "")
            )
        if not result["grasps"]:
            print("no grasp found")
        if result["categories"]:
            print("categories: " + ", ".join(f"{c['label']} {c['score']:.2f}" for c in result["categories"][:3]))
    if args.out:
        img = overlay(result)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(args.out), np.ascontiguousarray(img[..., ::-1])):
            print(f"grasp-detect: error: could not write {args.out}", file=sys.stderr)
            return 1
        print(f"wrote {args.out} ({img.shape[1]}x{img.shape[0]})")
    return 0


def cli() -> None:
    sys.exit(main(get_args_parser().parse_args()))


if __name__ == "__main__":
    cli()
