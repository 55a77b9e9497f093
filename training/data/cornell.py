"""Cornell Grasping Dataset layout: ``NN/pcdNNNNr.png`` with its depth and rectangles.

Per image ``pcdNNNN`` in a folder ``NN/``:

* ``pcdNNNNr.png``: RGB, 640 x 480;
* depth: ``pcdNNNNd.tiff`` (float32 metres) or, in the original download, the
  point cloud ``pcdNNNN.txt`` (PCD ascii, made into a depth image by
  :func:`training.data.pointcloud.read_pcd_depth`);
* ``pcdNNNNcpos.txt`` / ``pcdNNNNcneg.txt``: positive / negative rectangles.

``objects.csv`` (columns ``image,object_id,object,category``), in the root or
beside an image folder, gives object ids (for object-wise splits) and
categories; images it does not list are their own object with no category.
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

from training.data.records import DatasetError, GraspRecord

DEPTH_CHOICES = ("auto", "tiff", "pcd")
_RGB = re.compile(r"^(pcd\d+)r\.png$")


def read_objects_csv(path: Path) -> dict[str, tuple[str, str | None]]:
    """``objects.csv`` -> ``{image: (object_id, category or None)}``."""
    try:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            cols = reader.fieldnames or []
            if "image" not in cols or "object_id" not in cols:
                raise DatasetError(f"{path}: needs columns 'image,object_id[,object,category]', has {cols}")
            out: dict[str, tuple[str, str | None]] = {}
            for row in reader:
                image = (row.get("image") or "").strip()
                if not image:
                    continue
                category = (row.get("category") or "").strip() or None
                out[image] = ((row.get("object_id") or "").strip() or image, category)
            return out
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise DatasetError(f"{path}: unreadable objects file ({exc})") from None


def _objects_for(root: Path, folders: set[Path]) -> dict[str, tuple[str, str | None]]:
    candidates = (
        {root / "objects.csv"} | {d / "objects.csv" for d in folders} | {d.parent / "objects.csv" for d in folders}
    )
    table: dict[str, tuple[str, str | None]] = {}
    for p in sorted(candidates):
        if p.is_file():
            table.update(read_objects_csv(p))
    return table


def find_cornell(root: str | Path, depth: str = "auto", source: str | None = None) -> list[GraspRecord]:
    """Every labelled image under ``root`` (searched recursively), sorted by image id.

    ``depth``: ``auto`` uses the TIFF where present and the point cloud
    otherwise; ``tiff`` or ``pcd`` insists on one (the other is ignored).
    ``source`` defaults to ``synthetic`` for a folder written by ``grasp-synth``
    (it holds ``synthetic.json``) and ``cornell`` otherwise.
    Raises :class:`DatasetError` naming the file when an image lacks its
    rectangles or its depth, or when ``root`` holds no Cornell images.
    """
    if depth not in DEPTH_CHOICES:
        raise ValueError(f"depth must be one of {', '.join(DEPTH_CHOICES)}, got {depth!r}")
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: not a directory")
    rgbs = sorted(p for p in root.rglob("pcd*r.png") if _RGB.match(p.name))
    if not rgbs:
        raise DatasetError(f"{root}: no Cornell images (NN/pcdNNNNr.png) found")
    if source is None:
        source = "synthetic" if (root / "synthetic.json").is_file() else "cornell"
    objects = _objects_for(root, {p.parent for p in rgbs})
    records: list[GraspRecord] = []
    for rgb in rgbs:
        m = _RGB.match(rgb.name)
        assert m is not None
        stem = m.group(1)
        folder = rgb.parent
        pos = folder / f"{stem}cpos.txt"
        if not pos.is_file():
            raise DatasetError(f"{pos}: positive rectangle file missing for {rgb.name}")
        neg = folder / f"{stem}cneg.txt"
        tiff, pcd = folder / f"{stem}d.tiff", folder / f"{stem}.txt"
        has_tiff, has_pcd = tiff.is_file() and depth != "pcd", pcd.is_file() and depth != "tiff"
        if not has_tiff and not has_pcd:
            wanted = {"auto": f"{tiff.name} or {pcd.name}", "tiff": tiff.name, "pcd": pcd.name}[depth]
            raise DatasetError(f"{folder / wanted.split(' ')[0]}: depth file missing for {rgb.name} (wanted {wanted})")
        object_id, category = objects.get(stem, (stem, None))
        records.append(
            GraspRecord(
                image_id=stem,
                rgb_path=rgb,
                depth_path=tiff if has_tiff else None,
                pcd_path=pcd if pcd.is_file() else None,
                pos_path=pos,
                neg_path=neg if neg.is_file() else None,
                object_id=object_id,
                category=category,
                source=source,
            )
        )
    records.sort(key=lambda r: r.image_id)
    return records
