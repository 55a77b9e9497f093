"""Model soups: the uniform average of the weights of fine-tunings that start from the same weights.

Fine-tuning runs that share their starting point and differ only in seed (views, order, fresh heads)
end in one basin of the loss, and the average of their weights scores at least as well as they do on
average, at the cost of one model at inference (Wortsman et al., "Model soups", ICML 2022). On 54
training images the seed alone moves a Cornell fold by several images; the soup trades CPU time at
training for less of that luck.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from training.models import read_checkpoint, save_checkpoint


def soup_state(states: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """The uniform average of ``state_dict`` s with the same keys and shapes.

    Floating-point tensors are averaged (in float64, returned in their dtype); integer buffers (a
    batch-norm's ``num_batches_tracked``) are the first member's. Inputs are not modified.
    """
    if not states:
        raise ValueError("a soup needs at least one member")
    first = states[0]
    for i, s in enumerate(states[1:], start=1):
        if s.keys() != first.keys():
            raise ValueError(f"member {i} has other weights than member 0: {sorted(set(s) ^ set(first))[:5]}")
    out: dict[str, torch.Tensor] = {}
    for k, v in first.items():
        shapes = {tuple(s[k].shape) for s in states}
        if len(shapes) > 1:
            raise ValueError(f"{k}: members differ in shape {sorted(shapes)}")
        if v.is_floating_point():
            out[k] = torch.stack([s[k].double() for s in states]).mean(dim=0).to(v.dtype)
        else:
            out[k] = v.clone()
    return out


def soup_checkpoints(members: Sequence[str | Path], out: str | Path) -> dict[str, Any]:
    """Average the checkpoints ``members`` (same model config) into the checkpoint ``out``; returns it.

    The soup keeps the first member's config, preprocessing, categories, data and epoch; it has no
    optimizer state (it is no run's state, so it cannot be resumed) and records its members under ``soup``.
    """
    ckpts = [read_checkpoint(p) for p in members]
    if not ckpts:
        raise ValueError("a soup needs at least one member")
    for p, c in zip(members[1:], ckpts[1:], strict=True):
        if c["config"] != ckpts[0]["config"]:
            raise ValueError(f"{p}: its model config differs from {members[0]}'s")
    soup = dict(ckpts[0])
    soup["model"] = soup_state([c["model"] for c in ckpts])
    soup["optimizer"] = {}
    soup["scheduler"] = {}
    soup["soup"] = {
        "members": [str(p) for p in members],
        "seeds": [c.get("train", {}).get("seed") for c in ckpts],
        "member_metrics": [c.get("metrics", {}) for c in ckpts],
    }
    save_checkpoint(out, soup)
    return soup


def train_soup(out: str | Path, n: int, train_member: Callable[[Path, int], Path]) -> Path:
    """Train ``n`` members, ``train_member(out / f"seed{i}", i)`` returning member ``i``'s checkpoint, and write
    their soup to ``out/last.pt``, which it returns. The callers train member ``i`` with seed ``base + i`` and
    every member's fresh weights from the base seed (``TrainConfig.init_seed``)."""
    members = [train_member(Path(out) / f"seed{i}", i) for i in range(n)]
    soup_checkpoints(members, Path(out) / "last.pt")
    return Path(out) / "last.pt"
