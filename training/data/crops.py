"""``cornell-crops``: RGB-only Cornell views already at the serving scale (``../shared/data/cornell-crops``).

Layout: ``NN/pcdSSSScKr.jpg`` (view ``K`` of scene ``SSSS``, 224 x 224 RGB: a 320 px crop of the
640 x 480 frame after a random rotation and shift, resized to 224) and ``NN/pcdSSSScKcpos.txt``
(positive rectangles in that view's pixels, this project's corner order). No depth, no negatives,
no object ids: the four views of a scene form one group, so a split never separates them.
Training side only: these are never a test fold.
"""

from __future__ import annotations

import re
from pathlib import Path

from training.data.errors import DatasetError
from training.data.records import GraspRecord

SOURCE = "cornell-crops"
_RGB = re.compile(r"^(pcd(\d+)c(\d+))r\.jpg$")


def find_crops(root: str | Path) -> list[GraspRecord]:
    """Every labelled view under ``root`` (searched recursively), sorted by view id."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: not a directory")
    records: list[GraspRecord] = []
    for rgb in sorted(root.rglob("pcd*c*r.jpg")):
        m = _RGB.match(rgb.name)
        if m is None:
            continue
        stem = m.group(1)
        pos = rgb.parent / f"{stem}cpos.txt"
        if not pos.is_file():
            raise DatasetError(f"{pos}: positive rectangle file missing for {rgb.name}")
        records.append(
            GraspRecord(
                image_id=stem,
                rgb_path=rgb,
                depth_path=None,
                pcd_path=None,
                pos_path=pos,
                neg_path=None,
                object_id=f"pcd{m.group(2)}",
                category=None,
                source=SOURCE,
            )
        )
    if not records:
        raise DatasetError(f"{root}: no cornell-crops views (NN/pcdSSSScKr.jpg) found")
    return records
