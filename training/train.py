"""``grasp-train``: train a grasp detector (Redmon & Angelova 2015) and write checkpoints, metrics and curves.

The command line of :func:`training.loop.fit` (what it writes is described there). Under ``torchrun``
every process is one rank of a data-parallel run (:mod:`training.distributed`).
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
from typing import Any

from training.args import add_train_args, check_backbone_options, model_config_from_args, train_config_from_args
from training.config import TrainConfig
from training.data.categories import head_categories
from training.distributed import World, main_first, process_group
from training.loop import NonFiniteLossError, fit
from training.models import ModelConfig, read_checkpoint
from training.views import split_records


def get_args_parser(add_help: bool = True) -> argparse.ArgumentParser:
    """The flags of ``grasp-train``; their defaults are the bundled model's recipe (:mod:`training.args`)."""
    p = argparse.ArgumentParser(description="Train a grasp detector (Redmon & Angelova 2015).", add_help=add_help)
    p.add_argument(
        "--data", nargs="+", required=True, help="datasets: cornell:PATH, jacquard:PATH, synthetic:N[:SEED] (several)"
    )
    p.add_argument("--val-data", nargs="*", default=[], help="validation datasets (default: hold out --val-fraction)")
    p.add_argument(
        "--val-fraction", type=float, default=TrainConfig.val_fraction, help="objects held out without --val-data"
    )
    p.add_argument("--out", default=TrainConfig.out, help="output folder (checkpoints, metrics.jsonl, curves.png)")
    p.add_argument("--resume", default=None, help="checkpoint to continue from (its model config wins)")
    add_train_args(p)
    return p


def configs_from_args(args: argparse.Namespace) -> tuple[ModelConfig, TrainConfig]:
    try:
        model_cfg, cfg = model_config_from_args(args), train_config_from_args(args)
        check_backbone_options(model_cfg, cfg)
    except ValueError as exc:
        raise SystemExit(f"grasp-train: {exc}") from None
    return model_cfg, cfg


def main(args: argparse.Namespace, command: str | None = None) -> dict[str, Any]:
    """``grasp-train``: one process, or (under ``torchrun``) one rank of a data-parallel run.

    ``command``: what to record as the run's command line (default: this process's own).
    """
    with process_group() as world:
        return run(args, world, command)


def run(args: argparse.Namespace, world: World, command: str | None = None) -> dict[str, Any]:
    from training.data.sources import parse_sources

    model_cfg, cfg = configs_from_args(args)
    with main_first(world):  # rank 0 generates synthetic:N data into the cache, the others then read it
        records = parse_sources(cfg.data)
        val_records = parse_sources(cfg.val_data) if cfg.val_data else []
        mix_records = parse_sources(cfg.mix) if cfg.mix else []  # acc-model: mixed batches
    if cfg.val_data:
        train_records = records
    else:
        train_records, val_records = split_records(records, cfg.val_fraction, cfg.seed)
    resume = None
    if args.resume:
        resume = read_checkpoint(args.resume)
        # The checkpoint's network wins: its weights only fit its own config.
        model_cfg = ModelConfig.from_dict(resume["config"], pretrained=False)
        categories = list(resume.get("categories", []))
    else:
        categories = head_categories(r.category for r in [*train_records, *mix_records]) if args.classify else []
        if args.classify and not categories:
            raise SystemExit(
                "--classify needs categories, but no training image has one (Cornell objects.csv has them)"
            )
        model_cfg = dataclasses.replace(model_cfg, num_classes=len(categories))
    if command is None:
        command = shlex.join(["grasp-train", *sys.argv[1:]]) if sys.argv else ""
    try:
        return fit(model_cfg, cfg, train_records, val_records, categories, resume, command, mix_records)
    except NonFiniteLossError as exc:
        raise SystemExit(str(exc)) from None


def cli() -> None:
    main(get_args_parser().parse_args())


if __name__ == "__main__":
    cli()
