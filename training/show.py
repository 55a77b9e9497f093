"""``grasp-show PATH --out sheet.png``: a contact sheet of images with their ground-truth grasps.

Opening edges (``p0 -> p1``, ``p2 -> p3``, along the closing direction) and
plate edges (``p1 -> p2``, ``p3 -> p0``, where the jaws sit) are drawn in two
colours with a legend, so the label conventions can be checked by eye: on a
correct label the plate edges lie beside the object on either side of the
part to grasp, and the opening edges cross it.

``PATH`` is any data spec of :func:`training.data.sources.parse_source`
(a folder, ``cornell:PATH``, ``jacquard:PATH``, ``synthetic:N``). ``--view``
picks what is drawn: the original image (``raw``), the network's test-time
input (``test``: centre crop, resized) or a random training view
(``augment``); network views show the ``(S, S, C)`` uint8 input as the network
sees it (with the default RGD layout, depth is in the blue channel).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from service.draw import draw_grasps, draw_legend
from service.preprocess import DEPTH_MODES, PreprocessSpec
from training.data.augment import augment, test_view
from training.data.records import GraspRecord, load_sample
from training.data.sources import parse_source

VIEWS = ("raw", "test", "augment")


def pick(records: list[GraspRecord], n: int) -> list[GraspRecord]:
    """``n`` records spread evenly over the list (all of them if there are fewer)."""
    if n >= len(records):
        return list(records)
    idx = np.linspace(0, len(records) - 1, n).round().astype(int)
    return [records[i] for i in idx]


def tile(
    record: GraspRecord, view: str, size: int, spec: PreprocessSpec, rng: np.random.Generator, max_grasps: int = 0
) -> np.ndarray:
    """One ``(size, size', 3)`` uint8 tile: the image scaled to ``size`` px high, grasps and a caption drawn.

    ``max_grasps > 0`` draws only that many grasps, spread over the list (Jacquard scenes hold hundreds).
    """
    sample = load_sample(record)
    if view == "raw":
        img, grasps = sample.rgb, sample.grasps
    elif view == "test":
        img, grasps = test_view(sample, spec)
    else:
        img, grasps = augment(sample, rng, spec)
    img = np.ascontiguousarray(img[..., :3])
    k = size / img.shape[0]
    small = cv2.resize(img, (round(img.shape[1] * k), size), interpolation=cv2.INTER_AREA)
    # Scale corners with the same pixel-centre convention as cv2.resize.
    shown = grasps
    if 0 < max_grasps < len(grasps):
        shown = grasps[np.linspace(0, len(grasps) - 1, max_grasps).round().astype(int)]
    drawn = draw_grasps(small, (shown + 0.5) * k - 0.5, best_first=False)
    caption = f"{record.image_id[:24]}  {record.category or record.object_id[:12]}  {len(shown)}/{len(grasps)} grasps"
    cv2.rectangle(drawn, (0, 0), (drawn.shape[1], 18), (0, 0, 0), -1)
    cv2.putText(drawn, caption, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
    return drawn


def contact_sheet(tiles: list[np.ndarray], cols: int, title: str) -> np.ndarray:
    """Tiles (equal heights) in a grid under a legend strip -> ``(H, W, 3)`` uint8 RGB."""
    cols = max(1, min(cols, len(tiles)))
    th = tiles[0].shape[0]
    tw = max(t.shape[1] for t in tiles)
    rows = -(-len(tiles) // cols)
    pad = 4
    legend_h = 86
    sheet = np.full((legend_h + rows * (th + pad) + pad, cols * (tw + pad) + pad, 3), 40, np.uint8)
    sheet[:legend_h] = 255
    sheet = draw_legend(sheet, origin=(8, 6))
    cv2.putText(sheet, title, (8, legend_h - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for i, t in enumerate(tiles):
        r, c = divmod(i, cols)
        y, x = legend_h + pad + r * (th + pad), pad + c * (tw + pad)
        sheet[y : y + th, x : x + t.shape[1]] = t
    return sheet


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="grasp-show", description="Draw a contact sheet of images with their grasps.")
    p.add_argument("path", help="data folder or spec: PATH, cornell:PATH, jacquard:PATH, synthetic:N[:SEED]")
    p.add_argument("--out", type=Path, default=Path("sheet.png"), help="output PNG (default sheet.png)")
    p.add_argument("--n", type=int, default=12, help="number of images, spread over the set (default 12)")
    p.add_argument("--cols", type=int, default=4, help="tiles per row (default 4)")
    p.add_argument("--size", type=int, default=300, help="tile height in pixels (default 300)")
    p.add_argument("--view", choices=VIEWS, default="raw", help="raw image, test-time or augmented network view")
    p.add_argument("--max-grasps", type=int, default=16, help="grasps drawn per image, 0 = all (default 16)")
    p.add_argument("--seed", type=int, default=0, help="seed of the augmented views (default 0)")
    p.add_argument(
        "--depth-mode", choices=DEPTH_MODES, default="range", help="depth channel of network views (default range)"
    )
    return p


def main(args: argparse.Namespace) -> Path:
    if args.n < 1:
        raise SystemExit("grasp-show: --n must be at least 1")
    records = pick(parse_source(args.path), args.n)
    spec = PreprocessSpec(depth_mode=args.depth_mode)
    rng = np.random.default_rng(args.seed)
    tiles = [
        tile(r, args.view, args.size, spec, rng, args.max_grasps) for r in tqdm(records, desc="grasp-show", unit="img")
    ]
    sheet = contact_sheet(tiles, args.cols, f"{args.path}  view={args.view}  {len(tiles)} images")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.out), sheet[..., ::-1]):
        raise SystemExit(f"grasp-show: could not write {args.out}")
    print(f"wrote {args.out} ({len(tiles)} images)")
    return Path(args.out)


def cli(argv: list[str] | None = None) -> None:
    main(get_args_parser().parse_args(argv))
