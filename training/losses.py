"""Losses of Redmon & Angelova (2015), on the output conventions of :mod:`service.decode`.

Ground truth travels as a padded batch: ``gt`` ``(N, M, 5)`` grasps
``[x, y, theta, h, w]`` in network-input pixels and ``count`` ``(N,)`` the
number of valid rows per image (the rest is padding). Picks are random each
time the loss sees an image, so over the epochs a network sees all of an
image's grasps without averaging them in one step:

* ``direct``: one random ground-truth grasp per image, squared error on
  ``[x, y, h, w, sin 2t, cos 2t]`` (positions and sizes as fractions of the
  input side);
* ``multigrasp``: up to ``max_picks`` (5) random grasps per image; the whole
  ``G x G`` heatmap is trained (binary cross-entropy on the raw logits, 1 in
  the cells holding a picked grasp's centre), the six grasp values only in
  those cells: every other cell's coordinates get no gradient;
* classification: cross-entropy, labels ``-1`` (unknown category) ignored.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

MAX_PICKS = 5


@dataclass
class LossWeights:
    """Relative weights of the loss terms (the paper sums them unweighted)."""

    heatmap: float = 1.0
    coords: float = 1.0
    classification: float = 1.0


def encode_targets(params: torch.Tensor, input_size: int) -> torch.Tensor:
    """``(..., 5)`` ``[x, y, theta, h, w]`` in pixels -> ``(..., 6)`` ``[x, y, h, w, sin 2t, cos 2t]``, fractions."""
    s = float(input_size)
    t = params[..., 2]
    return torch.stack(
        [
            params[..., 0] / s,
            params[..., 1] / s,
            params[..., 3] / s,
            params[..., 4] / s,
            torch.sin(2 * t),
            torch.cos(2 * t),
        ],
        dim=-1,
    )


def random_picks(
    count: torch.Tensor, max_rows: int, k: int, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Up to ``k`` distinct random rows of each image: ``(index (N, k) long, valid (N, k) bool)``."""
    n = count.shape[0]
    keys = torch.rand((n, max_rows), generator=generator, device=count.device)
    rows = torch.arange(max_rows, device=count.device)[None, :]
    keys = torch.where(rows < count[:, None], keys, torch.full_like(keys, 2.0))  # padding sorts last
    kk = min(k, max_rows)
    index = torch.argsort(keys, dim=1)[:, :kk]
    valid = torch.arange(kk, device=count.device)[None, :] < count[:, None]
    return index, valid


def direct_loss(
    pred: torch.Tensor, gt: torch.Tensor, count: torch.Tensor, input_size: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """``pred (N, 6)``: mean over images of the squared error to one random ground-truth grasp each."""
    has = count > 0
    if not bool(has.any()):
        return pred.sum() * 0.0
    index, _ = random_picks(count, gt.shape[1], 1, generator)
    picked = torch.gather(gt, 1, index[:, :, None].expand(-1, -1, 5))[:, 0]
    target = encode_targets(picked, input_size)
    err = ((pred - target) ** 2).sum(dim=1)
    return err[has].mean()


def multigrasp_targets(
    gt: torch.Tensor,
    count: torch.Tensor,
    grid: int,
    input_size: int,
    max_picks: int = MAX_PICKS,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pick up to ``max_picks`` grasps per image and place them in the grid.

    Returns ``heat (N, G, G)`` (1.0 where a picked grasp's centre lies) and
    ``values (N, 6, G, G)`` ``[dx, dy, h, w, sin 2t, cos 2t]`` (valid where
    ``heat`` is 1): ``dx, dy`` the centre's offset inside its cell in cell
    units, ``h, w`` fractions of the input side. Two picks in one cell: the lower ground-truth row wins.
    """
    n = gt.shape[0]
    heat = torch.zeros((n, grid, grid), dtype=gt.dtype, device=gt.device)
    values = torch.zeros((n, 6, grid, grid), dtype=gt.dtype, device=gt.device)
    if gt.shape[1] == 0:
        return heat, values
    index, valid = random_picks(count, gt.shape[1], max_picks, generator)
    picked = torch.gather(gt, 1, index[:, :, None].expand(-1, -1, 5))  # (N, k, 5)
    enc = encode_targets(picked, input_size)  # (N, k, 6)
    u = enc[..., 0] * grid
    v = enc[..., 1] * grid
    col = u.floor().clamp(0, grid - 1)
    row = v.floor().clamp(0, grid - 1)
    cell_vals = torch.stack(
        [(u - col).clamp(0, 1), (v - row).clamp(0, 1), enc[..., 2], enc[..., 3], enc[..., 4], enc[..., 5]], -1
    )
    b = torch.arange(n, device=gt.device)[:, None].expand_as(col)
    b, r, c, gi = b[valid], row.long()[valid], col.long()[valid], index[valid]
    # Two picks in one cell: the ground-truth row listed first wins, so the cell's target does not
    # flip between draws (which would teach it the average of two grasps, often not a grasp).
    cell = (b * grid + r) * grid + c
    first = torch.full((n * grid * grid,), gt.shape[1], dtype=torch.long, device=gt.device)
    first = first.scatter_reduce(0, cell, gi, reduce="amin")
    win = gi == first[cell]
    heat[b, r, c] = 1.0
    values[b[win], :, r[win], c[win]] = cell_vals[valid][win]
    return heat, values


def multigrasp_loss(
    pred: torch.Tensor,
    gt: torch.Tensor,
    count: torch.Tensor,
    input_size: int,
    weights: LossWeights | None = None,
    max_picks: int = MAX_PICKS,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``pred (N, 7, G, G)`` raw -> ``(loss, {"heatmap", "coords"})``.

    Heatmap: binary cross-entropy summed over the grid, mean over images.
    Coordinates: squared error summed over the six values, mean over the
    cells that hold a picked grasp; zero (and no gradient) elsewhere.
    """
    w = weights or LossWeights()
    grid = pred.shape[-1]
    heat, values = multigrasp_targets(gt.to(pred.dtype), count, grid, input_size, max_picks, generator)
    n = pred.shape[0]
    heat_loss = F.binary_cross_entropy_with_logits(pred[:, 0], heat, reduction="sum") / max(n, 1)
    cells = heat > 0
    if bool(cells.any()):
        diff = (pred[:, 1:] - values) ** 2  # (N, 6, G, G)
        coord_loss = diff.permute(0, 2, 3, 1)[cells].sum(dim=1).mean()
    else:
        coord_loss = pred[:, 1:].sum() * 0.0
    return w.heatmap * heat_loss + w.coords * coord_loss, {"heatmap": heat_loss.detach(), "coords": coord_loss.detach()}


def classification_loss(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Cross-entropy over images with a known category (``labels >= 0``); 0 when there are none."""
    if not bool((labels >= 0).any()):
        return logits.sum() * 0.0
    return F.cross_entropy(logits, labels, ignore_index=-1)


def grasp_loss(
    head: str,
    out: dict[str, torch.Tensor],
    gt: torch.Tensor,
    count: torch.Tensor,
    labels: torch.Tensor | None,
    input_size: int,
    weights: LossWeights | None = None,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The training loss of any head: ``(total, {term: value})``."""
    w = weights or LossWeights()
    parts: dict[str, float] = {}
    if head == "direct":
        total = w.coords * direct_loss(out["grasp"], gt.to(out["grasp"].dtype), count, input_size, generator)
        parts["grasp"] = float(total.detach())
    elif head == "multigrasp":
        total, mg = multigrasp_loss(out["grasp"], gt, count, input_size, w, generator=generator)
        parts.update({k: float(v) for k, v in mg.items()})
    else:
        raise ValueError(f"unknown head {head!r}; valid heads: direct, multigrasp")
    if "class_logits" in out and labels is not None:
        cls = classification_loss(out["class_logits"], labels)
        parts["class"] = float(cls.detach())
        total = total + w.classification * cls
    parts["loss"] = float(total.detach())
    return total, parts
