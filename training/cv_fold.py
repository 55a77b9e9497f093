"""One fine-tuned cross-validation fold: its training (a single run or a soup) and its test, for ``grasp-cv``'s
separate protocol (:mod:`training.cv`) and its joint one (:mod:`training.joint_cv`) alike."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader

from training.config import TrainConfig
from training.cv_config import CVConfig
from training.data.records import GraspRecord
from training.evaluation import evaluate
from training.loop import fit
from training.models import ModelConfig, completed_epochs
from training.soup import train_soup
from training.views import GraspViews, collate


def evaluate_fold(
    model: torch.nn.Module, samples: Sequence[Any], mcfg: ModelConfig, categories: Sequence[str], depth: bool
) -> dict[str, Any]:
    """The rectangle metric on a fold's test-time views, with depth or as an RGB-only camera sees them."""
    views = GraspViews(samples, mcfg.preprocess_spec(), categories, False, depth=depth)
    return evaluate(model, DataLoader(views, batch_size=16, collate_fn=collate), mcfg.head, mcfg.input_size, categories)


def fit_fold(
    cfg: CVConfig,
    mcfg: ModelConfig,
    out: Path,
    train_records: Sequence[GraspRecord],
    test_records: Sequence[GraspRecord],
    categories: Sequence[str],
    mix_records: Sequence[GraspRecord] = (),
    tcfg: TrainConfig | None = None,
) -> None:
    """One fold's fine-tuning into ``out/last.pt``: one run, or with ``cfg.soup > 1`` that many runs (seeds
    ``seed + i``, each in ``out/seedI``, each resumable) and the average of their weights. ``mix_records``
    and ``tcfg`` (default ``cfg.train``): as :func:`training.loop.fit`'s, every member's."""
    base = tcfg or cfg.train

    def run_config(path: Path) -> TrainConfig:
        return dataclasses.replace(base, out=str(path), plot=False, validate="last")

    if cfg.soup <= 1:
        fit(mcfg, run_config(out), train_records, test_records, categories, mix_records=mix_records)
        return

    def member(path: Path, i: int) -> Path:
        if completed_epochs(path / "last.pt") < base.epochs:
            member_cfg = dataclasses.replace(run_config(path), seed=base.seed + i, init_seed=base.seed)
            fit(mcfg, member_cfg, train_records, test_records, categories, mix_records=mix_records)
        return path / "last.pt"

    train_soup(out, cfg.soup, member)
