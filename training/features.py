"""Cached backbone features of augmented views, so that heads on a frozen backbone train in seconds.

A frozen backbone (eval mode, ImageNet BatchNorm statistics) maps every
view to the same features every time, so the features of ``K`` augmented
views per image are computed once, together with the views' labels moved by
the augmentation, and every fold and head of a cross-validation trains on
them. Features are stored as float16 ``(V, Cf, s, s)``.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader

from training.models import save_checkpoint
from training.views import Batch, GraspViews, collate


@dataclass
class FeatureCache:
    """``feats (V, Cf, s, s)`` float16, per-view ``corners`` (network px), ``labels (V,)`` and ``owner (V,)``
    (index of the view's sample in the list the cache was made from)."""

    feats: torch.Tensor
    corners: list[np.ndarray]
    labels: torch.Tensor
    owner: np.ndarray

    def __len__(self) -> int:
        return int(self.feats.shape[0])

    def select(self, owners: Sequence[int]) -> FeatureCache:
        """The views whose sample index is in ``owners``."""
        keep = np.flatnonzero(np.isin(self.owner, np.asarray(list(owners), dtype=np.int64)))
        t = torch.from_numpy(keep)
        return FeatureCache(self.feats[t], [self.corners[i] for i in keep], self.labels[t], self.owner[keep])

    def save(self, path: str | Path) -> None:
        """Write the cache atomically (tensors only, so it loads with ``weights_only=True``)."""
        save_checkpoint(
            path,
            {
                "feats": self.feats,
                "corners": [torch.from_numpy(np.asarray(c, dtype=np.float64)) for c in self.corners],
                "labels": self.labels,
                "owner": torch.from_numpy(self.owner),
            },
        )

    @classmethod
    def load(cls, path: str | Path) -> FeatureCache:
        d = torch.load(path, map_location="cpu", weights_only=True)
        return cls(d["feats"], [c.numpy() for c in d["corners"]], d["labels"], d["owner"].numpy())

    @staticmethod
    def concat(caches: Sequence[FeatureCache]) -> FeatureCache:
        return FeatureCache(
            torch.cat([c.feats for c in caches]),
            [x for c in caches for x in c.corners],
            torch.cat([c.labels for c in caches]),
            np.concatenate([c.owner for c in caches]),
        )


@torch.no_grad()
def cache_features(
    backbone: nn.Module, views: GraspViews, batch_size: int = 32, progress: bool = False, desc: str = "features"
) -> FeatureCache:
    """Run the (frozen) backbone over every item of ``views`` once."""
    from tqdm import tqdm

    backbone.eval()
    loader = DataLoader(views, batch_size=batch_size, shuffle=False, collate_fn=collate, num_workers=0)
    feats, corners, labels = [], [], []
    with tqdm(total=len(views), desc=desc, unit="view", disable=not progress, leave=False) as bar:
        for b in loader:
            feats.append(backbone(b.x).to(torch.float16))
            corners.extend(b.corners)
            labels.append(b.labels)
            bar.update(b.x.shape[0])
    owner = np.arange(len(views)) % len(views.samples)
    return FeatureCache(torch.cat(feats), corners, torch.cat(labels), owner)


def feature_batches(
    cache: FeatureCache, batch_size: int, shuffle: bool, generator: torch.Generator | None = None
) -> Iterator[Batch]:
    """:class:`~training.views.Batch` es of cached features (``x`` float32) for training or evaluating a head."""
    n = len(cache)
    order = torch.randperm(n, generator=generator) if shuffle else torch.arange(n)
    for s in range(0, n, batch_size):
        idx = order[s : s + batch_size]
        items = [(cache.feats[i].float(), cache.corners[i], int(cache.labels[i])) for i in idx.tolist()]
        yield collate(items)
