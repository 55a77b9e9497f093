"""Network-ready training and test views of loaded samples, and their collation into batches.

:class:`GraspViews` turns :class:`~training.data.records.Sample` s into ``(x, corners, label)``
items (augmented for training, the test-time crop otherwise); :func:`collate` pads their grasps
into a :class:`Batch`, and :func:`collate_sizes` into one batch per view size (wide RGB-D views beside crop
views, ``--view-size``). :func:`load_samples` decodes every image once, so epochs never decode again.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from service.geometry import corners_to_params
from service.preprocess import PreprocessSpec, normalize
from training.data.augment import AugmentConfig, augment, test_view
from training.data.records import RGB_ONLY_SOURCES, GraspRecord, Sample, load_sample


def wide_spec(spec: PreprocessSpec, view_size: int) -> PreprocessSpec:
    """``spec`` for views of ``view_size`` network px at the same scale: the crop grows with the output side.

    Raises :class:`ValueError` where the crop would pass the image's short side (``crop_fraction`` over 1).
    """
    fraction = spec.crop_fraction * view_size / spec.input_size
    if not 0 < fraction <= 1:
        most = int(spec.input_size / spec.crop_fraction) // 32 * 32
        raise ValueError(
            f"a view of {view_size} px at the serving scale needs {fraction:.2f} of the image's short side; "
            f"at most {most} px for this model (input {spec.input_size}, crop fraction {spec.crop_fraction:.3f})"
        )
    return dataclasses.replace(spec, input_size=view_size, crop_fraction=fraction)


def categories_of(records: Iterable[GraspRecord]) -> list[str]:
    """Sorted known categories: the class index order of a classification head."""
    return sorted({r.category for r in records if r.category})


class GraspViews(Dataset):
    """Network-ready views of loaded samples.

    ``train``: ``views`` random augmented views of every sample per epoch
    (index ``i`` is view ``i // n`` of sample ``i % n``), drawn from
    ``(seed, epoch, i)``; otherwise the test-time centre crop of every sample.
    An item is ``(x (C, S, S) float32, corners (M, 4, 2) network px, label)``,
    ``label`` the category index or -1.
    """

    def __init__(
        self,
        samples: Sequence[Sample],
        spec: PreprocessSpec,
        categories: Sequence[str],
        train: bool,
        views: int = 1,
        seed: int = 0,
        augment_cfg: AugmentConfig | None = None,
        depth: bool = True,
        view_size: int = 0,
    ) -> None:
        self.samples = list(samples)
        # Training views of the frames (not the crops, already views at the input size) at view_size.
        self.wide = wide_spec(spec, view_size) if train and view_size and view_size != spec.input_size else None
        self.depth = depth
        self.spec = spec
        self.index = {c: i for i, c in enumerate(categories)}
        self.train = train
        self.views = views if train else 1
        self.seed = seed
        self.epoch = 0
        self.augment_cfg = augment_cfg or AugmentConfig()

    def __len__(self) -> int:
        return len(self.samples) * self.views

    def view(self, i: int) -> tuple[np.ndarray, np.ndarray, int]:
        """``(uint8 (S, S, C) image, (M, 4, 2) corners, label)`` of item ``i``."""
        s = self.samples[i % len(self.samples)]
        if self.train:
            rng = np.random.default_rng([self.seed, self.epoch, i])
            spec = self.wide if self.wide is not None and s.record.source not in RGB_ONLY_SOURCES else self.spec
            img, corners = augment(s, rng, spec, self.augment_cfg)
        else:
            img, corners = test_view(s, self.spec, depth=self.depth)
        cat = s.record.category
        return img, corners, self.index.get(cat, -1) if cat else -1

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray, int]:
        img, corners, label = self.view(i)
        return normalize(img, self.spec), corners, label


@dataclass
class Batch:
    """A collated batch: ``x (N, ...)``, ``corners`` list of ``(M_i, 4, 2)`` arrays, padded ``gt (N, M, 5)`` grasps
    ``[x, y, theta, h, w]`` in network px with ``count (N,)`` valid rows, ``labels (N,)`` (-1 unknown)."""

    x: torch.Tensor
    corners: list[np.ndarray]
    gt: torch.Tensor
    count: torch.Tensor
    labels: torch.Tensor


def collate(items: Sequence[tuple[Any, np.ndarray, int]]) -> Batch:
    xs = [torch.as_tensor(x) for x, _, _ in items]
    corners = [np.asarray(c, dtype=np.float64).reshape(-1, 4, 2) for _, c, _ in items]
    m = max(1, max(len(c) for c in corners))
    gt = torch.zeros((len(items), m, 5), dtype=torch.float32)
    for i, c in enumerate(corners):
        if len(c):
            gt[i, : len(c)] = torch.from_numpy(corners_to_params(c)).float()
    count = torch.tensor([len(c) for c in corners], dtype=torch.long)
    labels = torch.tensor([lab for _, _, lab in items], dtype=torch.long)
    return Batch(torch.stack(xs), corners, gt, count, labels)


def collate_sizes(items: Sequence[tuple[Any, np.ndarray, int]]) -> list[Batch]:
    """:func:`collate` of each view size's items (in order of first appearance): one batch per size."""
    by_size: dict[tuple[int, ...], list[tuple[Any, np.ndarray, int]]] = {}
    for item in items:
        by_size.setdefault(tuple(np.shape(item[0])), []).append(item)
    return [collate(group) for group in by_size.values()]


def load_samples(records: Sequence[GraspRecord], progress: bool = False) -> list[Sample]:
    from tqdm import tqdm

    return [load_sample(r) for r in tqdm(records, desc="loading", disable=not progress, leave=False)]


def split_records(
    records: Sequence[GraspRecord], fraction: float, seed: int
) -> tuple[list[GraspRecord], list[GraspRecord]]:
    """Hold out ``fraction`` of the objects (all images of an object on one side) for validation."""
    groups = sorted({r.group for r in records})
    rng = np.random.default_rng(seed)
    n_val = round(len(groups) * fraction)
    if fraction > 0 and len(groups) > 1:
        n_val = min(max(n_val, 1), len(groups) - 1)
    val_groups = {groups[i] for i in rng.permutation(len(groups))[:n_val]}
    return [r for r in records if r.group not in val_groups], [r for r in records if r.group in val_groups]
