"""One canonical category list for cornell and cornell-crops, and the crops' objects file."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from training.data.categories import CATEGORIES, CORNELL_CATEGORIES, category_index, head_categories
from training.data.cornell import find_cornell
from training.data.crops import crop_categories, find_crops
from training.data.errors import DatasetError


def test_fifteen_categories_with_cornells_eight_first() -> None:
    assert len(CATEGORIES) == len(set(CATEGORIES)) == 15
    assert CATEGORIES[:8] == CORNELL_CATEGORIES
    assert [category_index(c) for c in CATEGORIES] == list(range(15))
    assert category_index(None) == -1
    with pytest.raises(ValueError, match="valid categories: footwear, eyewear"):
        category_index("spaceship")


def test_every_labelled_category_of_both_sources_is_canonical(cornell_root: Path, crops_root: Path) -> None:
    cornell = {r.category for r in find_cornell(cornell_root)}
    assert cornell == set(CORNELL_CATEGORIES)  # all 8, and only those
    crops = {r.category for r in find_crops(crops_root)}
    assert crops == set(CATEGORIES)


def test_crop_categories_reads_every_scene(crops_root: Path) -> None:
    table = crop_categories(crops_root)
    assert len(table) == 557
    ids = sorted({int(v[0]) for v in table.values()})
    assert ids == list(range(100, 289))
    assert table["pcd0201"] == ("100", "blue toothpaste tube", "personal care", False)
    unsure = sum(v[3] for v in table.values())
    assert 20 < unsure < 110  # "about 1 scene in 10"
    # Records carry the object and its category: the four views of a scene share them.
    recs = find_crops(crops_root)
    by_scene = {r.image_id[:7]: (r.object_id, r.category) for r in recs}
    assert all(by_scene[s] == (v[0], v[2]) for s, v in table.items())


def _write_crops(root: Path, rows: list[list[str]]) -> None:
    d = root / "02"
    d.mkdir(parents=True)
    for scene in ("pcd0200", "pcd0201"):
        (d / f"{scene}c1r.jpg").write_bytes(b"")
        (d / f"{scene}c1cpos.txt").write_text("1 1\n2 1\n2 2\n1 2\n")
    with (root / "objects.csv").open("w", newline="") as f:
        csv.writer(f).writerows([["scene", "object_id", "object", "category", "unsure"], *rows])


def test_a_bad_category_names_the_file_line_and_the_valid_ones(tmp_path: Path) -> None:
    _write_crops(tmp_path, [["pcd0200", "100", "a mug", "kitchenware", "0"], ["pcd0201", "101", "x", "gadget", "1"]])
    with pytest.raises(DatasetError, match=r"objects.csv:3: unknown category 'gadget'; valid categories"):
        find_crops(tmp_path)


def test_an_unlisted_scene_is_its_own_object_without_category(tmp_path: Path) -> None:
    _write_crops(tmp_path, [["pcd0200", "100", "a mug", "kitchenware", "0"]])
    recs = {r.image_id: r for r in find_crops(tmp_path)}
    assert (recs["pcd0200c1"].object_id, recs["pcd0200c1"].category) == ("100", "kitchenware")
    assert (recs["pcd0201c1"].object_id, recs["pcd0201c1"].category) == ("pcd0201", None)


def test_a_class_head_names_all_fifteen_whatever_subset_it_trains_on() -> None:
    # Cornell's 20 objects span 8 of the 15: the head still has a logit for each of the 15, in one order.
    assert head_categories(["tool", None, "container", "tool"]) == list(CATEGORIES)
    assert head_categories([None, None]) == []
    # A dataset of one's own categories keeps its own (sorted), so its labels stay trainable.
    assert head_categories(["apple", "pear", None]) == ["apple", "pear"]
