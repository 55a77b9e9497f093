"""One sample's outputs -> ranked grasps in the sent image's pixels, each with its object's category when the
model has a per-pixel category map; for the default crop and for a region or the whole frame alike.

* Default crop (:class:`service.preprocess.CropBox`) and no ``class_map``: exactly
  :func:`service.postprocess.rank`, so a request without ``roi`` answers as it always did.
* A region (:class:`service.region.RegionBox`): the dense maps ``(5, Hm, Wm)`` of the padded input are cropped
  back to the region, then peaks over the whole map with non-maximum suppression
  (:func:`service.readout.dense_peaks`), so ``top_k`` spans every object in it and a grasp found twice is one.
* ``class_map`` ``(C, Hm, Wm)`` logits (card ``onnx.class_map_output``): each grasp's category is the softmax of
  the map read at the grasp's centre (``dense.category_readout: "centre"``, the default) or the mean of the
  softmax over the map pixels the grasp's rectangle covers (``"rectangle"``). The frame's ``categories`` come
  from the global ``class_logits`` where the model has them, else from the class map pooled over the frame,
  each pixel weighted by its grasp quality.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from service.arrays import F32, U8
from service.card import DenseDecoding, ModelCard
from service.depth import StoredDepth
from service.formats import DEFAULT_MAX_PIXELS
from service.geometry import FloatArray, params_to_corners
from service.preprocess import CropBox, preprocess
from service.readout import decode_categories, decode_grasps, decode_region_maps, softmax
from service.region import RegionBox, Roi, check_roi_allowed, region_box, region_input

Category = tuple[str, float]
READOUTS = ("centre", "rectangle")


@dataclass(frozen=True)
class Readout:
    """``params`` ``(K, 5)`` ``[x, y, theta, h, w]`` in image pixels and ``scores`` ``(K,)``, best first; the
    frame's ``categories``; ``grasp_categories`` one ``(label, score)`` per grasp, or ``None`` (no class map)."""

    params: FloatArray
    scores: FloatArray
    categories: list[Category]
    grasp_categories: list[Category] | None = None


def grasp_categories(
    class_map: npt.ArrayLike, net_params: npt.ArrayLike, stride: float, labels: list[str], readout: str = "centre"
) -> list[Category]:
    """Each grasp's ``(label, probability)`` from the class-map logits ``(C, Hm, Wm)``; grasps in network pixels.

    ``centre``: the softmax at the map pixel under the grasp's centre; ``rectangle``: the mean softmax over the
    map pixels whose centres the grasp's rectangle covers (its centre pixel where it covers none).
    """
    if readout not in READOUTS:
        raise ValueError(f"category readout must be one of {', '.join(READOUTS)}, got {readout!r}")
    logits = np.asarray(class_map, dtype=np.float64)
    if logits.ndim != 3 or logits.shape[0] != len(labels):
        raise ValueError(f"class map must have shape ({len(labels)}, H, W), got {logits.shape}")
    p = np.asarray(net_params, dtype=np.float64).reshape(-1, 5)
    _, hm, wm = logits.shape
    probs = softmax(logits, axis=0)
    # network pixel x sits at map pixel (x + 0.5) / stride - 0.5
    cols = np.clip(np.rint((p[:, 0] + 0.5) / stride - 0.5), 0, wm - 1).astype(np.intp)
    rows = np.clip(np.rint((p[:, 1] + 0.5) / stride - 0.5), 0, hm - 1).astype(np.intp)
    out: list[Category] = []
    corners = params_to_corners(p) if readout == "rectangle" and len(p) else None
    for k in range(len(p)):
        vec = probs[:, rows[k], cols[k]]
        if corners is not None:
            mask = np.zeros((hm, wm), np.uint8)
            poly = np.rint(((corners[k] + 0.5) / stride - 0.5) * 16).astype(np.int32)  # 4 fractional bits
            cv2.fillPoly(mask, [poly], 1, lineType=cv2.LINE_8, shift=4)
            if mask.any():
                vec = probs[:, mask.astype(bool)].mean(axis=1)
        i = int(np.argmax(vec))
        out.append((labels[i], float(vec[i])))
    return out


def pooled_categories(class_map: npt.ArrayLike, quality: npt.ArrayLike, labels: list[str]) -> list[Category]:
    """The frame's categories from the class map alone: the softmax pooled over the map, each pixel weighted by
    its grasp quality (a plain mean where no pixel has any), highest first."""
    probs = softmax(np.asarray(class_map, dtype=np.float64), axis=0)
    q = np.nan_to_num(np.clip(np.asarray(quality, dtype=np.float64), 0.0, None))
    w = q if q.sum() > 0 else np.ones_like(q)
    pooled = (probs * w).sum(axis=(1, 2)) / w.sum()
    order = np.argsort(-pooled, kind="stable")
    return [(labels[i], float(pooled[i])) for i in order]


def supported_cells(raised: npt.NDArray[np.bool_], stride: int, shape: tuple[int, int]) -> npt.NDArray[np.bool_]:
    """``(H, W)`` raised network pixels -> ``(Hm, Wm)`` map cells (``stride`` pixels a side) with a raised pixel
    in them or in one of their eight neighbours."""
    hm, wm = shape
    grid = np.zeros((hm * stride, wm * stride), bool)
    h, w = min(raised.shape[0], grid.shape[0]), min(raised.shape[1], grid.shape[1])
    grid[:h, :w] = raised[:h, :w]
    cells = np.asarray(grid.reshape(hm, stride, wm, stride).any(axis=(1, 3)), np.uint8)
    return np.asarray(cv2.dilate(cells, np.ones((3, 3), np.uint8)) > 0)


def rank_raised_first(maps: npt.ArrayLike, raised: npt.NDArray[np.bool_], stride: int) -> FloatArray:
    """Dense maps ``(5, Hm, Wm)`` -> a copy whose quality is 0 in the cells with nothing raised near them
    (:func:`supported_cells`), unless nothing is raised anywhere (then unchanged: an object too flat for the
    depth to show, or no depth).

    Why: over a whole frame the model's quality is 0.2 to 0.4 on the floor, box corners and the table's edge,
    above many an unseen object's; on a table, what can be grasped stands above it (docs/accuracy.md).
    """
    g = np.array(maps, dtype=np.float64)
    ok = supported_cells(raised, stride, (g.shape[1], g.shape[2]))
    if ok.any():
        g[0] = np.where(ok, g[0], 0.0)
    return g


def read_out(outputs: dict[str, Any], box: CropBox | RegionBox, card: ModelCard, top_k: int | None = None) -> Readout:
    """One sample's outputs (rows of :meth:`service.runtime.Runtime.predict`) -> :class:`Readout`."""
    spec = card.spec()
    class_map = outputs.get("class_map")
    if isinstance(box, CropBox):
        # The default crop: decoded as it always was (service.postprocess.rank); a class map only adds each
        # grasp's category.
        net, scores = decode_grasps(card.head, outputs["grasp"], spec.input_size, top_k, **card.decode_options())
        cats = decode_categories(outputs["class_logits"], card.categories) if "class_logits" in outputs else []
        params = box.to_image(net)
        if class_map is None:
            return Readout(params, scores, cats)
        stride = spec.input_size / np.asarray(class_map).shape[-1]
        if not cats:
            cats = pooled_categories(class_map, np.asarray(outputs["grasp"])[0], card.categories)
        return Readout(params, scores, cats, grasp_categories(class_map, net, stride, card.categories, _readout(card)))
    maps = np.asarray(outputs["grasp"])
    stride = box.pad_h / maps.shape[-2]
    # the maps of the padding are not the region's
    hm, wm = -(-box.out_h // round(stride)), -(-box.out_w // round(stride))
    maps = maps[:, :hm, :wm]
    if box.raised is not None:
        maps = rank_raised_first(maps, box.raised, round(stride))
    opts = card.decode_options()
    net_params, scores = decode_region_maps(
        maps,
        stride,
        spec.input_size,
        top_k,
        nms_radius=(card.dense or DenseDecoding()).region_nms_radius,
        min_quality=opts.get("min_quality", 0.0),
        subpixel=opts.get("subpixel", True),
    )
    cats = decode_categories(outputs["class_logits"], card.categories) if "class_logits" in outputs else []
    per_grasp = None
    if class_map is not None:
        cm = np.asarray(class_map)[:, :hm, :wm]
        if not cats:
            cats = pooled_categories(cm, maps[0], card.categories)
        per_grasp = grasp_categories(cm, net_params, stride, card.categories, _readout(card))
    return Readout(box.to_image(net_params), scores, cats, per_grasp)


def _readout(card: ModelCard) -> str:
    return card.dense.category_readout if card.dense is not None else "centre"


def prepare_input(
    rgb: U8, depth: F32 | StoredDepth, card: ModelCard, roi: Roi | None = None, max_pixels: int = DEFAULT_MAX_PIXELS
) -> tuple[F32, CropBox | RegionBox]:
    """Decoded RGB-D -> network input and its box: the default crop (``roi=None``, exactly
    :func:`service.inputs.prepare`) or the region (refused with :class:`BadInput` when the card cannot see one).
    For in-process callers (``grasp-detect``, ``grasp-eval``); the server's pipeline does the same steps."""
    if roi is None:
        return preprocess(rgb, depth, card.spec())
    check_roi_allowed(roi, card.name, card.version, card.regions)
    box = region_box(roi, rgb.shape[0], rgb.shape[1], card.spec(), max_pixels)
    return region_input(rgb, depth, box, card.spec())
