"""Losses of Redmon & Angelova (2015), on the output conventions of :mod:`service.readout`.

Ground truth travels as a padded batch: ``gt`` ``(N, M, 5)`` grasps
``[x, y, theta, h, w]`` in network-input pixels and ``count`` ``(N,)`` the
number of valid rows per image (the rest is padding).

* ``direct``: one random ground-truth grasp per image (the paper's), squared error on
  ``[x, y, h, w, sin 2t, cos 2t]`` (positions and sizes as fractions of the
  input side);
* ``multigrasp``: the whole ``G x G`` heatmap is trained (binary cross-entropy,
  mean over the cells; 1 in every cell holding a ground-truth centre), the six
  grasp values only in those cells, each against the ground-truth grasp of the
  cell nearest its prediction: a fixed target, not a draw that changes per step;
* ``dense``: per-pixel maps (:func:`dense_loss`, targets from :mod:`training.dense_targets`);
* classification: cross-entropy, labels ``-1`` (unknown category) ignored; for a dense model with a
  ``class_map``, per-pixel cross-entropy over the pixels that hold a grasp (:func:`class_map_loss`), each
  pixel labelled with its grasp's category: ``labels`` ``(N,)`` gives every grasp of an image the image's
  category, ``(N, M)`` (padded like ``gt``) one category per grasp.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from service.geometry import params_to_corners
from training.dense_targets import dense_class_targets, dense_targets

GRASP_VALUES = 6


def params_list(gt: torch.Tensor, count: torch.Tensor) -> list[np.ndarray]:
    """Padded ``gt (N, M, 5)`` + ``count`` -> per image ``(M_i, 4, 2)`` corners (numpy)."""
    g = gt.detach().double().numpy()
    return [params_to_corners(g[i, : int(count[i])]) for i in range(g.shape[0])]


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


def cell_assignment(
    gt: torch.Tensor, count: torch.Tensor, grid: int, input_size: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Every valid ground-truth grasp in its grid cell: ``(flat cell index (K,), values (K, 6), image (K,))``.

    ``values`` are ``[dx, dy, h, w, sin 2t, cos 2t]``: ``dx, dy`` the centre's offset inside its cell and
    ``h, w`` in cell units (fractions of the input side times ``grid``), so that all six are of order 1.
    The flat index is ``(image * grid + row) * grid + col``.
    """
    n, m = gt.shape[0], gt.shape[1]
    valid = torch.arange(m, device=gt.device)[None, :] < count[:, None]
    enc = encode_targets(gt, input_size)  # (N, M, 6)
    u, v = enc[..., 0] * grid, enc[..., 1] * grid
    col = u.floor().clamp(0, grid - 1)
    row = v.floor().clamp(0, grid - 1)
    vals = torch.stack(
        [
            (u - col).clamp(0, 1),
            (v - row).clamp(0, 1),
            enc[..., 2] * grid,
            enc[..., 3] * grid,
            enc[..., 4],
            enc[..., 5],
        ],
        -1,
    )
    b = torch.arange(n, device=gt.device)[:, None].expand(n, m)
    cell = (b * grid + row.long()) * grid + col.long()
    return cell[valid], vals[valid], b[valid]


def multigrasp_targets(
    gt: torch.Tensor, count: torch.Tensor, grid: int, input_size: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The heatmap target ``heat (N, G, G)`` (1 in every cell holding a ground-truth centre) and the
    assignment of :func:`cell_assignment` ``(cell (K,), values (K, 6))`` for the coordinates.

    The target of a cell never changes from step to step: it is the set of every ground-truth grasp
    centred in it, and the loss trains the cell against the member nearest its prediction.
    """
    n = gt.shape[0]
    heat = torch.zeros(n * grid * grid, dtype=gt.dtype, device=gt.device)
    cell, vals, _ = cell_assignment(gt, count, grid, input_size)
    heat[cell] = 1.0
    return heat.view(n, grid, grid), cell, vals


def multigrasp_loss(
    pred: torch.Tensor,
    gt: torch.Tensor,
    count: torch.Tensor,
    input_size: int,
    weights: LossWeights | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``pred (N, 7, G, G)`` -> ``(loss, {"heatmap", "coords", "size"})``.

    Heatmap: binary cross-entropy, mean over all cells. Coordinates: for each cell that holds
    ground truth, the squared error (summed over the six values, sizes in cell units) to the
    nearest of its ground-truth grasps; mean over those cells. Other cells' coordinates get no gradient.
    ``size`` (logged only) is the mean absolute size error of the assigned grasps, in input pixels.
    """
    w = weights or LossWeights()
    n, _, grid, _ = pred.shape
    gt = gt.to(pred.dtype)
    heat, cell, vals = multigrasp_targets(gt, count, grid, input_size)
    heat_loss = F.binary_cross_entropy_with_logits(pred[:, 0].float(), heat.float())
    if cell.numel():
        # The head outputs sizes as fractions of the input side (service.readout); compare them in cell units.
        unit = torch.tensor([1.0, 1.0, grid, grid, 1.0, 1.0], dtype=pred.dtype, device=pred.device)
        flat = pred[:, 1:].permute(0, 2, 3, 1).reshape(-1, GRASP_VALUES) * unit  # (N G G, 6)
        err = ((flat[cell] - vals) ** 2).sum(dim=1)  # (K,)
        best = torch.full((n * grid * grid,), float("inf"), dtype=err.dtype, device=err.device)
        best = best.scatter_reduce(0, cell, err, reduce="amin", include_self=True)
        cells = torch.unique(cell)
        coord_loss = best[cells].mean()
        with torch.no_grad():
            size_err = (flat[cell][:, 2:4] - vals[:, 2:4]).abs().mean() * input_size / grid
    else:
        coord_loss = pred[:, 1:].sum() * 0.0
        size_err = coord_loss.detach()
    total = w.heatmap * heat_loss + w.coords * coord_loss
    return total, {"heatmap": heat_loss.detach(), "coords": coord_loss.detach(), "size_px": size_err}


def classification_loss(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Cross-entropy over images with a known category (``labels >= 0``); 0 when there are none."""
    if not bool((labels >= 0).any()):
        return logits.sum() * 0.0
    return F.cross_entropy(logits, labels, ignore_index=-1)


def grasp_labels(labels: torch.Tensor, count: torch.Tensor) -> list[int | np.ndarray]:
    """Per image, its category (``labels (N,)``) or its grasps' categories (``labels (N, M)``, first ``count``)."""
    if labels.ndim == 1:
        return [int(v) for v in labels]
    return [labels[i, : int(count[i])].cpu().numpy() for i in range(labels.shape[0])]


def class_map_loss(class_map: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """``class_map (N, C, H, W)`` logits against ``targets (N, H, W)`` (-1 ignored): mean cross-entropy over the
    labelled pixels; 0 when there are none."""
    if not bool((targets >= 0).any()):
        return class_map.sum() * 0.0
    return F.cross_entropy(class_map.float(), targets, ignore_index=-1)


def grasp_loss(
    head: str,
    out: dict[str, torch.Tensor],
    gt: torch.Tensor,
    count: torch.Tensor,
    labels: torch.Tensor | None,
    input_size: int,
    weights: LossWeights | None = None,
    generator: torch.Generator | None = None,
    size_unit: int | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The training loss of any head: ``(total, {term: value})``.

    ``input_size``: the views' side in network px; ``size_unit``: the model's input side where the views are
    wider (``--view-size``, dense head only), the unit of the dense head's sizes.
    """
    w = weights or LossWeights()
    parts: dict[str, float] = {}
    if size_unit not in (None, input_size) and head != "dense":
        raise ValueError(f"views of {input_size} px on a model of {size_unit}: only the dense head runs at any size")
    if head == "direct":
        total = w.coords * direct_loss(out["grasp"], gt.to(out["grasp"].dtype), count, input_size, generator)
        parts["grasp"] = float(total.detach())
    elif head == "multigrasp":
        total, mg = multigrasp_loss(out["grasp"], gt, count, input_size, w)
        parts.update({k: float(v) for k, v in mg.items()})
    elif head == "dense":
        raw = out["dense_raw"]
        targets = torch.from_numpy(dense_targets(params_list(gt, count), input_size, raw.shape[-1], size_unit))
        total, dn = dense_loss(raw, targets, w)
        parts.update({k: float(v) for k, v in dn.items()})
    else:
        raise ValueError(f"unknown head {head!r}; valid heads: direct, multigrasp, dense")
    if labels is not None and labels.ndim == 2 and "class_map" not in out:
        raise ValueError("one category per grasp (labels (N, M)) needs a dense model's class_map")
    if "class_map" in out and labels is not None:
        cmap = out["class_map"]
        ct = dense_class_targets(params_list(gt, count), grasp_labels(labels, count), input_size, cmap.shape[-1])
        cls = class_map_loss(cmap, torch.from_numpy(ct).to(cmap.device))
        parts["class"] = float(cls.detach())
        total = total + w.classification * cls
    elif "class_logits" in out and labels is not None:
        cls = classification_loss(out["class_logits"], labels)
        parts["class"] = float(cls.detach())
        total = total + w.classification * cls
    parts["loss"] = float(total.detach())
    return total, parts


def dense_loss(
    raw: torch.Tensor, targets: torch.Tensor, weights: LossWeights | None = None
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``raw (N, 5, H, W)`` (quality logit, cos, sin, log w, log h) against :func:`~training.dense_targets`.

    Quality: binary cross-entropy, mean over every pixel. Angle (cos, sin) and log sizes: squared
    error and smooth L1, mean over the pixels that hold a grasp (the mask), so the size error is
    not diluted by the empty background.
    """
    w = weights or LossWeights()
    raw = raw.float()
    q_loss = F.binary_cross_entropy_with_logits(raw[:, 0], targets[:, 0])
    mask = targets[:, 5] > 0
    if bool(mask.any()):
        m = mask[:, None].expand(-1, 2, -1, -1)
        angle = ((raw[:, 1:3] - targets[:, 1:3]) ** 2)[m].mean() * 2
        size = F.smooth_l1_loss(raw[:, 3:5][m], targets[:, 3:5][m], beta=0.25) * 2
    else:
        angle = size = raw[:, 1:].sum() * 0.0
    total = w.heatmap * q_loss + w.coords * (angle + size)
    return total, {"quality": q_loss.detach(), "angle": angle.detach(), "size": size.detach()}
