"""The canonical object categories: one ordered list, so a class index means the same thing for every source.

The 15 of ``cornell-crops/objects.csv``; the first 8 are those of ``cornell/objects.csv``, in the order
the data README lists them. A class head trained on :data:`CATEGORIES` has logit ``i`` for
``CATEGORIES[i]``, whichever dataset an image came from.
"""

from __future__ import annotations

from collections.abc import Iterable

CORNELL_CATEGORIES = (
    "footwear",
    "eyewear",
    "electronics",
    "office",
    "tool",
    "food box",
    "personal care",
    "container",
)
CATEGORIES = (
    *CORNELL_CATEGORIES,
    "kitchenware",
    "bottle",
    "toy",
    "sports",
    "clothing",
    "food",
    "other",
)
_INDEX = {c: i for i, c in enumerate(CATEGORIES)}


def category_index(category: str | None) -> int:
    """Position of ``category`` in :data:`CATEGORIES`; -1 for ``None`` (unknown); ``ValueError`` naming the valid
    ones for a label outside the list."""
    if category is None:
        return -1
    try:
        return _INDEX[category]
    except KeyError:
        raise ValueError(f"unknown category {category!r}; valid categories: {', '.join(CATEGORIES)}") from None


def check_categories(labels: Iterable[str | None], where: str) -> None:
    """``ValueError`` naming ``where`` when a label is not a canonical category."""
    for label in labels:
        try:
            category_index(label)
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None


def head_categories(labels: Iterable[str | None]) -> list[str]:
    """A class head's categories for training images with these labels: all of :data:`CATEGORIES` when every
    label is one of them (Cornell, ``cornell-crops`` and Jacquard images alike), so the head names the 15
    whatever subset a run sees; else the sorted labels themselves (a dataset of one's own categories)."""
    known = {label for label in labels if label}
    if known <= set(CATEGORIES):
        return list(CATEGORIES) if known else []
    return sorted(known)
