"""Drawing grasp rectangles on images (numpy + OpenCV only; used by ``grasp-show``, ``grasp-detect`` and the service).

Corners follow :mod:`service.geometry`: ``(M, 4, 2)`` in pixels, ``p0 -> p1``
and ``p2 -> p3`` run along the closing direction (*opening edges*, length
``w``), ``p1 -> p2`` and ``p3 -> p0`` along the plates (*plate edges*, length
``h``: where the gripper's jaws sit). The two kinds are drawn in different
colours so the convention can be checked by eye.
"""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

U8 = npt.NDArray[np.uint8]

#: RGB colours.
OPENING_COLOUR = (255, 40, 40)  # red: p0->p1, p2->p3, along the closing direction
PLATE_COLOUR = (30, 220, 255)  # cyan: p1->p2, p3->p0, the jaws
_SUB = 4  # sub-pixel bits for cv2 drawing
_FAINT_ALPHA = 0.55


def _thickness(image: U8) -> int:
    return max(1, round(min(image.shape[:2]) / 240))


def _polyline(img: U8, a: npt.NDArray[np.float64], b: npt.NDArray[np.float64], colour: tuple[int, ...], t: int) -> None:
    pa = (round(float(a[0]) * (1 << _SUB)), round(float(a[1]) * (1 << _SUB)))
    pb = (round(float(b[0]) * (1 << _SUB)), round(float(b[1]) * (1 << _SUB)))
    cv2.line(img, pa, pb, colour, t, lineType=cv2.LINE_AA, shift=_SUB)


def _draw_one(img: U8, c: npt.NDArray[np.float64], t: int, centre: bool) -> None:
    for i, j in ((0, 1), (2, 3)):
        _polyline(img, c[i], c[j], OPENING_COLOUR, t)
    for i, j in ((1, 2), (3, 0)):
        _polyline(img, c[i], c[j], PLATE_COLOUR, t)
    if centre:
        m = c.mean(axis=0)
        cv2.circle(
            img, (round(m[0] * (1 << _SUB)), round(m[1] * (1 << _SUB))), (t + 1) << _SUB, (255, 255, 0), -1,
            lineType=cv2.LINE_AA, shift=_SUB,
        )  # fmt: skip


def draw_grasps(
    image_rgb: npt.ArrayLike,
    corners: npt.ArrayLike,
    scores: npt.ArrayLike | None = None,
    best_first: bool = True,
) -> U8:
    """A copy of ``image_rgb`` (``(H, W, 3)`` uint8 RGB, or ``(H, W)`` grey) with the grasps ``(M, 4, 2)`` drawn.

    With ``scores`` ``(M,)`` the grasps are ranked by score, highest first;
    without, they are taken in the given order. With ``best_first`` the top
    grasp is drawn thick, last (on top) and with a centre dot, the others
    thinner and half transparent; without, all are drawn alike (ground truth).
    Non-finite corners are skipped. The input is not modified.
    """
    img = np.asarray(image_rgb)
    if img.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {img.dtype}")
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ValueError(f"image must be (H, W, 3), got shape {img.shape}")
    out = np.ascontiguousarray(img[..., :3]).copy()
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    order = np.arange(len(c))
    if scores is not None:
        s = np.asarray(scores, dtype=np.float64).reshape(-1)
        if s.shape[0] != len(c):
            raise ValueError(f"{len(c)} grasps but {s.shape[0]} scores")
        order = np.argsort(-s, kind="stable")
    c = c[order]
    c = c[np.isfinite(c).all(axis=(1, 2))] if len(c) else c
    if len(c) == 0:
        return out
    t = _thickness(out)
    if not best_first:
        for g in c:
            _draw_one(out, g, t, centre=False)
        return out
    if len(c) > 1:
        layer = out.copy()
        for g in c[1:][::-1]:
            _draw_one(layer, g, t, centre=False)
        out = cv2.addWeighted(layer, _FAINT_ALPHA, out, 1.0 - _FAINT_ALPHA, 0.0)
    _draw_one(out, c[0], t + 1, centre=True)
    return np.asarray(out, dtype=np.uint8)


def draw_legend(image_rgb: npt.ArrayLike, origin: tuple[int, int] = (8, 8), scale: float = 0.5) -> U8:
    """A copy of ``image_rgb`` with a small legend of the two edge colours at ``origin`` (top-left, pixels)."""
    out = np.ascontiguousarray(np.asarray(image_rgb, dtype=np.uint8)).copy()
    entries = (
        ("opening edge p0-p1, p2-p3 (closing direction, w)", OPENING_COLOUR),
        ("plate edge p1-p2, p3-p0 (jaws, h)", PLATE_COLOUR),
    )
    font = cv2.FONT_HERSHEY_SIMPLEX
    line_h = round(26 * scale * 2)
    x, y = origin
    width = max(cv2.getTextSize(text, font, scale, 1)[0][0] for text, _ in entries) + int(60 * scale) + 16
    cv2.rectangle(out, (x, y), (x + width, y + line_h * len(entries) + 8), (255, 255, 255), -1)
    for k, (text, colour) in enumerate(entries):
        yy = y + 4 + line_h * k + line_h // 2
        cv2.line(out, (x + 8, yy), (x + 8 + int(50 * scale), yy), colour, max(2, int(4 * scale)), cv2.LINE_AA)
        cv2.putText(out, text, (x + 16 + int(50 * scale), yy + int(8 * scale)), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return out
