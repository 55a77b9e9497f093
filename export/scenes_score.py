"""Scoring a model on the development scene sets (:mod:`export.scenes_build`) through the service's own steps.

Every frame goes through :func:`service.inputs.decode_images` (from the files' bytes),
:func:`service.region_readout.prepare_input` (``roi=full`` by default: the whole frame at the default crop's
scale), :class:`service.runtime.OnnxRuntime` at batch 1 and :func:`service.region_readout.read_out` with
``top_k`` (5). Metrics, each with a 95 % bootstrap interval over objects (resampling objects, not frames, so
that the many views of one object count as one piece of evidence):

* ``top_grasp_accuracy``: frames whose top-ranked grasp is correct (the rectangle metric of
  :func:`service.geometry.match_matrix` against the union of the frame's objects' rectangles), as grasp-eval;
* ``objects_found``: objects with a correct grasp among the top ``top_k``; a grasp counts for the object whose
  rectangles it matches (the best-overlapping one where it matches two);
* ``grasp_category_accuracy``: of those correct grasps, the fraction whose own category (the model's
  per-pixel class map) is its object's; only objects whose category is one of the model's labels count,
  ``null`` when the model names no category per grasp.

``fold``: only the frames whose objects are all in that object-wise fold of the manifest, so that a fold's model
is scored only on objects it never trained on; ``seen_in_training`` counts the objects whose source image is in
the card's training data (:func:`export.eval.trained_images`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from tqdm import tqdm

from export.scenes_build import FORMAT, MANIFEST
from service.card import ModelCard
from service.geometry import iou_matrix, match_matrix, params_to_corners
from service.inputs import check_depth_sent, decode_images
from service.region import Roi
from service.region_readout import Readout, prepare_input, read_out
from service.runtime import Runtime
from training.data.records import Corners, DatasetError, read_cornell_rectangles


@dataclass(frozen=True)
class SceneObject:
    object_id: str
    category: str | None
    grasps: Corners
    fold: int
    source_image: Path


@dataclass(frozen=True)
class SceneFrame:
    image: Path
    depth: Path | None
    objects: tuple[SceneObject, ...]


Detect = Callable[[SceneFrame], Readout]


def load_scenes(folder: str | Path) -> tuple[dict[str, Any], list[SceneFrame]]:
    """A set written by ``grasp-scenes build``: its manifest and its frames (rectangles read)."""
    root = Path(folder)
    path = root / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: not a grasp-scenes set ({exc})") from None
    if manifest.get("format") != FORMAT:
        raise DatasetError(f"{path}: format {manifest.get('format')!r}, expected {FORMAT!r}")
    frames = [
        SceneFrame(
            root / f["image"],
            root / f["depth"] if f.get("depth") else None,
            tuple(
                SceneObject(
                    str(o["object_id"]),
                    o.get("category"),
                    read_cornell_rectangles(root / o["grasps"])[0],
                    int(o["fold"]),
                    Path(o["source_image"]),
                )
                for o in f["objects"]
            ),
        )
        for f in manifest["frames"]
    ]
    return manifest, frames


class RuntimeDetector:
    """The service's steps for one frame (module docstring); ``times`` holds each frame's seconds (decode to
    ranked grasps, file reading excluded)."""

    def __init__(self, runtime: Runtime, roi: Roi | None, top_k: int, use_depth: bool = True) -> None:
        self.runtime, self.roi, self.top_k, self.use_depth = runtime, roi, top_k, use_depth
        self.card: ModelCard = runtime.card
        self.times: list[float] = []

    def __call__(self, frame: SceneFrame) -> Readout:
        depth_sent = self.use_depth and frame.depth is not None
        check_depth_sent(self.card, depth_sent)
        rgb_b = frame.image.read_bytes()
        depth_b = frame.depth.read_bytes() if depth_sent and frame.depth is not None else None
        t0 = time.perf_counter()
        rgb, depth = decode_images(rgb_b, depth_b)
        x, box = prepare_input(rgb, depth, self.card, self.roi)
        out = self.runtime.predict(x[None])
        res = read_out({k: v[0] for k, v in out.items()}, box, self.card, top_k=self.top_k)
        self.times.append(time.perf_counter() - t0)
        return res


def owners(params: npt.ArrayLike, objects: Sequence[SceneObject]) -> npt.NDArray[np.intp]:
    """For each grasp ``(K, 5)``, the index of the object whose rectangles it matches (the best-overlapping
    one where it matches several), or -1."""
    p = np.asarray(params, np.float64).reshape(-1, 5)
    best = np.zeros((len(p), len(objects)))
    if len(p) == 0:
        return np.zeros(0, np.intp)
    corners = params_to_corners(p)
    for j, obj in enumerate(objects):
        if len(obj.grasps) == 0:
            continue
        m = match_matrix(p, obj.grasps)
        if m.any():
            best[:, j] = np.where(m, iou_matrix(corners, obj.grasps), 0.0).max(axis=1)
    return np.where(best.max(axis=1) > 0, best.argmax(axis=1), -1).astype(np.intp)


def score_frame(frame: SceneFrame, res: Readout, labels: set[str], top_k: int) -> dict[str, Any]:
    """One frame's outcome: top grasp correct, and per object found among the top ``top_k`` and the categories
    its correct grasps name."""
    params = np.asarray(res.params, np.float64).reshape(-1, 5)[:top_k]
    own = owners(params, frame.objects)
    objs = []
    for j, obj in enumerate(frame.objects):
        mine = np.flatnonzero(own == j)
        row: dict[str, Any] = {"object_id": obj.object_id, "category": obj.category, "fold": obj.fold}
        row["found"] = bool(len(mine))
        row["correct_grasps"] = len(mine)
        if res.grasp_categories is not None and obj.category in labels:
            named = [res.grasp_categories[i][0] for i in mine]
            row["named"] = named
            row["category_hits"] = sum(n == obj.category for n in named)
        objs.append(row)
    return {
        "image": frame.image.name,
        "top_correct": bool(len(own) and own[0] >= 0),
        "top_grasp": [round(float(v), 3) for v in params[0]] if len(params) else None,
        "grasps": len(params),
        "objects": objs,
    }


def bootstrap(
    hits: npt.ArrayLike, totals: npt.ArrayLike, clusters: Sequence[str], n: int = 2000, seed: int = 0
) -> tuple[float, float] | None:
    """95 % percentile interval of ``sum(hits) / sum(totals)`` resampling the ``clusters`` (objects) with
    replacement; ``None`` with no unit."""
    h, t = np.asarray(hits, np.float64), np.asarray(totals, np.float64)
    if t.sum() == 0:
        return None
    keys = sorted(set(clusters))
    index = {k: i for i, k in enumerate(keys)}
    c = np.array([index[k] for k in clusters])
    hs, ts = np.bincount(c, h, len(keys)), np.bincount(c, t, len(keys))
    pick = np.random.default_rng(seed).integers(len(keys), size=(n, len(keys)))
    den = ts[pick].sum(axis=1)
    stats = np.divide(hs[pick].sum(axis=1), den, out=np.full(n, np.nan), where=den > 0)
    lo, hi = np.nanpercentile(stats, [2.5, 97.5])
    return float(lo), float(hi)


def _metric(hits: list[int], totals: list[int], clusters: list[str], n: int) -> dict[str, Any]:
    total = int(np.sum(totals))
    value = float(np.sum(hits) / total) if total else None
    ci = bootstrap(hits, totals, clusters, n) if total else None
    return {"value": value, "ci95": None if ci is None else [round(ci[0], 4), round(ci[1], 4)], "n": total}


def summarize(rows: list[dict[str, Any]], has_categories: bool, n_boot: int = 2000) -> dict[str, Any]:
    """The three metrics of the module docstring over scored frames (:func:`score_frame` rows)."""
    frame_cluster = ["+".join(o["object_id"] for o in r["objects"]) for r in rows]
    objs = [o for r in rows for o in r["objects"]]
    ids = [o["object_id"] for o in objs]
    checked = [o for o in objs if "category_hits" in o]
    return {
        "top_grasp_accuracy": _metric([r["top_correct"] for r in rows], [1] * len(rows), frame_cluster, n_boot),
        "objects_found": _metric([o["found"] for o in objs], [1] * len(objs), ids, n_boot),
        "grasp_category_accuracy": (
            _metric(
                [o["category_hits"] for o in checked],
                [o["correct_grasps"] for o in checked],
                [o["object_id"] for o in checked],
                n_boot,
            )
            if has_categories
            else None
        ),
    }


def in_fold(frames: Sequence[SceneFrame], fold: int | None) -> list[SceneFrame]:
    """The frames whose objects are all in ``fold`` (all frames for ``None``)."""
    if fold is None:
        return list(frames)
    return [f for f in frames if all(o.fold == fold for o in f.objects)]


def score(
    frames: Sequence[SceneFrame],
    detect: Detect,
    labels: Sequence[str],
    has_grasp_categories: bool,
    top_k: int = 5,
    progress: bool = False,
    n_boot: int = 2000,
) -> dict[str, Any]:
    """Detect on every frame and score it; returns ``{"frames", "objects", "metrics", "per_frame"}``."""
    return pooled(score_rows(frames, detect, labels, top_k, progress), has_grasp_categories, n_boot)


def score_rows(
    frames: Sequence[SceneFrame], detect: Detect, labels: Sequence[str], top_k: int = 5, progress: bool = False
) -> list[dict[str, Any]]:
    """:func:`score_frame` of every frame (a :class:`DatasetError` when there is none)."""
    if not frames:
        raise DatasetError("no frame to score (an empty set, or no frame in that fold)")
    label_set = set(labels)
    return [score_frame(f, detect(f), label_set, top_k) for f in tqdm(frames, "grasp-scenes", disable=not progress)]


def pooled(rows: list[dict[str, Any]], has_grasp_categories: bool, n_boot: int = 2000) -> dict[str, Any]:
    """:func:`score`'s report over scored frames (rows of :func:`score_frame`, of one model or of several
    folds' models, each on its own fold's frames)."""
    return {
        "frames": len(rows),
        "objects": sum(len(r["objects"]) for r in rows),
        "distinct_objects": len({o["object_id"] for r in rows for o in r["objects"]}),
        "metrics": summarize(rows, has_grasp_categories, n_boot),
        "per_frame": rows,
    }


def seen_objects(frames: Sequence[SceneFrame], trained: set[Path] | None) -> int | None:
    """How many of the frames' objects come from an image the model was trained on (``None``: unknown)."""
    if trained is None:
        return None
    return sum(o.source_image.resolve() in trained for f in frames for o in f.objects)
