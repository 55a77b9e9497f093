"""Data specs for the command line, and layout detection.

A spec is one of

* ``cornell:PATH``: the Cornell layout under ``PATH`` (:func:`~training.data.cornell.find_cornell`);
* ``jacquard:PATH``: the Jacquard layout under ``PATH`` (:func:`~training.data.jacquard.find_jacquard`);
* ``crops:PATH``: RGB-only Cornell views at the serving scale (:func:`~training.data.crops.find_crops`);
* ``synthetic:N`` or ``synthetic:N:SEED``: ``N`` synthetic images (seed 0 by
  default), generated once into a cache folder (``$GRASP_CACHE_DIR``, else
  ``~/.cache/grasp-detect``) and reused; the same ``N`` and seed give the same files;
* a bare ``PATH``: the layout is detected (:func:`discover`).

``KIND[N]:PATH`` (e.g. ``crops[560]:PATH``) takes ``N`` of that layout's records, spread evenly over
its sorted list, so every folder (and with ``crops``, nearly every scene) is represented: a
fine-tuning run can replay part of the pretraining data at a fraction of its cost.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable
from pathlib import Path

from training.data.cornell import find_cornell
from training.data.crops import find_crops
from training.data.jacquard import find_jacquard
from training.data.records import DatasetError, GraspRecord

KINDS = ("cornell", "jacquard", "crops", "synthetic")
SYNTHETIC_MARKER = "synthetic.json"


def default_cache_dir() -> Path:
    env = os.environ.get("GRASP_CACHE_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "grasp-detect"


def detect_layout(path: str | Path) -> str:
    """``"cornell"``, ``"jacquard"``, ``"crops"`` or ``"synthetic"`` (Cornell layout written by ``grasp-synth``)."""
    root = Path(path)
    if not root.is_dir():
        raise DatasetError(f"{root}: not a directory")
    if (root / SYNTHETIC_MARKER).is_file():
        return "synthetic"
    has_cornell = next(root.rglob("pcd*r.png"), None) is not None
    has_jacquard = next(root.rglob("*_RGB.png"), None) is not None
    if not has_cornell and not has_jacquard and next(root.rglob("pcd*c*r.jpg"), None) is not None:
        return "crops"
    if has_cornell and has_jacquard:
        raise DatasetError(
            f"{root}: holds both Cornell and Jacquard images; name one with cornell:PATH or jacquard:PATH"
        )
    if has_cornell:
        return "cornell"
    if has_jacquard:
        return "jacquard"
    raise DatasetError(f"{root}: neither the Cornell layout (NN/pcdNNNNr.png) nor the Jacquard layout (*_RGB.png)")


def discover(path: str | Path) -> list[GraspRecord]:
    """All labelled images under ``path``, whichever layout it holds."""
    layout = detect_layout(path)
    if layout == "jacquard":
        return find_jacquard(path)
    if layout == "crops":
        return find_crops(path)
    return find_cornell(path, source=layout)


def synthetic_root(n: int, seed: int = 0, cache_dir: str | Path | None = None) -> Path:
    """The cache folder of ``n`` synthetic images for ``seed``, generated on first use."""
    from training.data.synthetic import GENERATOR_VERSION, SynthConfig, generate

    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    out = root / f"synthetic-v{GENERATOR_VERSION}-n{n}-seed{seed}"
    if not (out / SYNTHETIC_MARKER).is_file():
        # Depth as TIFF only: training reads the TIFF, and the ASCII point clouds took 10 s of every 11 (11 MB each).
        generate(out, n=n, seed=seed, cfg=SynthConfig(depth_files="tiff"), progress=False)
    return out


_SUBSET = re.compile(r"^(cornell|jacquard|crops)\[(\d+)\]$")


def evenly_spread(records: list[GraspRecord], n: int) -> list[GraspRecord]:
    """``n`` of ``records`` at evenly spaced positions, in their order (all of them when ``n >= len``)."""
    if n >= len(records):
        return list(records)
    step = len(records) / n
    return [records[int(i * step)] for i in range(n)]


def parse_source(spec: str, cache_dir: str | Path | None = None) -> list[GraspRecord]:
    """One data spec (module docstring) -> its records."""
    kind, sep, rest = spec.partition(":")
    subset = _SUBSET.match(kind) if sep else None
    if subset:
        n = int(subset.group(2))
        if n < 1:
            raise ValueError(f"bad data spec {spec!r}: the count in {kind!r} must be at least 1")
        return evenly_spread(parse_source(f"{subset.group(1)}:{rest}", cache_dir), n)
    if sep and kind in KINDS:
        if kind == "cornell":
            return find_cornell(rest)
        if kind == "jacquard":
            return find_jacquard(rest)
        if kind == "crops":
            return find_crops(rest)
        parts = rest.split(":")
        try:
            n = int(parts[0])
            seed = int(parts[1]) if len(parts) > 1 else 0
            if len(parts) > 2 or n < 1:
                raise ValueError
        except ValueError:
            raise ValueError(f"bad synthetic spec {spec!r}: expected synthetic:N or synthetic:N:SEED, N >= 1") from None
        return find_cornell(synthetic_root(n, seed, cache_dir), source="synthetic")
    if Path(spec).is_dir():
        return discover(spec)
    raise ValueError(
        f"bad data spec {spec!r}: expected one of {', '.join(k + ':...' for k in KINDS)} "
        "(cornell:PATH, jacquard:PATH, crops:PATH, synthetic:N[:SEED], a count as in crops[560]:PATH) "
        "or an existing folder"
    )


def parse_sources(specs: Iterable[str], cache_dir: str | Path | None = None) -> list[GraspRecord]:
    """Several specs, concatenated in order."""
    out: list[GraspRecord] = []
    for s in specs:
        out.extend(parse_source(s, cache_dir))
    return out
