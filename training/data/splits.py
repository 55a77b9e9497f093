"""Five-fold cross-validation splits, image-wise and object-wise (Redmon & Angelova 2015, section V).

* ``image``: images assigned to folds at random;
* ``object``: all images of one physical object (``GraspRecord.group``) in
  one fold, objects assigned at random and balanced by image count.

Both are deterministic for a seed. Folds are returned as
``[(train_indices, test_indices), ...]`` into the given record list, each
list sorted; the test folds partition ``range(len(records))``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from training.data.records import DatasetError, GraspRecord

SPLITS = ("image", "object")


def _folds_to_pairs(fold_of: np.ndarray, k: int) -> list[tuple[list[int], list[int]]]:
    idx = np.arange(len(fold_of))
    return [(idx[fold_of != f].tolist(), idx[fold_of == f].tolist()) for f in range(k)]


def kfold(
    records: Sequence[GraspRecord], k: int = 5, split: str = "image", seed: int = 0
) -> list[tuple[list[int], list[int]]]:
    """``k`` ``(train, test)`` index pairs; see the module docstring."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    if k < 2:
        raise ValueError(f"k must be at least 2, got {k}")
    n = len(records)
    rng = np.random.default_rng(seed)
    fold_of = np.empty(n, dtype=np.int64)
    if split == "image":
        if n < k:
            raise DatasetError(f"{n} images cannot be split into {k} image-wise folds")
        fold_of[rng.permutation(n)] = np.arange(n) % k
        return _folds_to_pairs(fold_of, k)

    groups: dict[tuple[str, str], list[int]] = {}
    for i, r in enumerate(records):
        groups.setdefault(r.group, []).append(i)
    if len(groups) < k:
        raise DatasetError(f"{len(groups)} objects cannot be split into {k} object-wise folds")
    keys = sorted(groups)
    order = [keys[i] for i in rng.permutation(len(keys))]
    # Largest objects first into the currently smallest fold (ties: lowest fold) balances image counts;
    # the stable sort keeps the random order among objects of equal size.
    order.sort(key=lambda g: -len(groups[g]))
    sizes = np.zeros(k, dtype=np.int64)
    for g in order:
        f = int(np.argmin(sizes))
        fold_of[groups[g]] = f
        sizes[f] += len(groups[g])
    return _folds_to_pairs(fold_of, k)
