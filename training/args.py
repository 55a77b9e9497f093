"""The training flags of ``grasp-train``, ``grasp-cv`` and ``make default-model``, declared once.

Every flag's default is the field's default in :class:`training.config.TrainConfig` or :data:`RECIPE_MODEL`,
so the three commands share one set of defaults: the bundled model's recipe (its card's ``training``
section). A wrong choice is refused by argparse with the list of valid ones.

:func:`add_train_args` adds them to a parser (``only``/``skip`` pick some, ``rename`` gives one another
option string); :func:`train_config_from_args` and :func:`model_config_from_args` build the configs back from
the parsed namespace, taking a default for every flag the parser lacks.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Collection, Mapping
from typing import Any

from service.preprocess import DEPTH_MODES, LAYOUTS, NORMALIZATIONS
from service.readout import HEADS
from training.config import OPTIMIZERS, PRECISIONS, SCHEDULES, VALIDATE, TrainConfig
from training.models import BACKBONES, ModelConfig

#: The bundled model's network: :class:`~training.models.ModelConfig`'s own defaults (which old checkpoints
#: lacking a key are read with, so they stay) but for the dense head and depth as height above the table.
RECIPE_MODEL = ModelConfig(head="dense", depth_mode="table")

_TRAIN = TrainConfig()

# (option, keyword arguments of add_argument); defaults come from _TRAIN and RECIPE_MODEL.
_FLAGS: tuple[tuple[str, dict[str, Any]], ...] = (
    # the network
    ("--backbone", {"default": RECIPE_MODEL.backbone, "choices": BACKBONES}),
    ("--head", {"default": RECIPE_MODEL.head, "choices": HEADS}),
    ("--classify", {"action": "store_true", "help": "also predict the object category (needs categories)"}),
    ("--grid", {"type": int, "default": RECIPE_MODEL.grid, "help": "MultiGrasp grid side"}),
    ("--input-size", {"type": int, "default": RECIPE_MODEL.input_size}),
    ("--layout", {"default": RECIPE_MODEL.layout, "choices": LAYOUTS}),
    (
        "--normalization",
        {"default": RECIPE_MODEL.normalization, "choices": NORMALIZATIONS, "help": "input normalisation"},
    ),
    (
        "--depth-mode",
        {"default": RECIPE_MODEL.depth_mode, "choices": DEPTH_MODES, "help": "depth range or height above table"},
    ),
    ("--no-pretrained", {"action": "store_true", "help": "random init for the EfficientNet-Lite backbones"}),
    ("--dropout", {"type": float, "default": RECIPE_MODEL.dropout}),
    (
        "--alexnet-width",
        {
            "type": float,
            "default": RECIPE_MODEL.alexnet_width,
            "help": "channel multiplier of the AlexNet convolutions",
        },
    ),
    ("--fc-sizes", {"type": int, "nargs": 2, "default": RECIPE_MODEL.fc_sizes, "help": "AlexNet hidden FC layers"}),
    ("--head-channels", {"type": int, "default": RECIPE_MODEL.head_channels, "help": "efficientnet head channels"}),
    ("--head-fc", {"type": int, "default": RECIPE_MODEL.head_fc, "help": "hidden units of the direct head"}),
    # the optimisation
    ("--freeze-backbone", {"action": "store_true", "help": "train the head only (backbone frozen, eval mode)"}),
    ("--epochs", {"type": int, "default": _TRAIN.epochs}),
    ("--batch-size", {"type": int, "default": _TRAIN.batch_size}),
    ("--lr", {"type": float, "default": _TRAIN.lr, "help": "learning rate (paper: 0.0005 with SGD)"}),
    ("--weight-decay", {"type": float, "default": _TRAIN.weight_decay, "help": "weight decay (paper: 0.001)"}),
    ("--optimizer", {"default": _TRAIN.optimizer, "choices": OPTIMIZERS}),
    ("--schedule", {"default": _TRAIN.schedule, "choices": SCHEDULES}),
    (
        "--backbone-lr-scale",
        {"type": float, "default": _TRAIN.backbone_lr_scale, "help": "encoder learning rate / --lr"},
    ),
    (
        "--freeze-blocks",
        {
            "type": int,
            "default": _TRAIN.freeze_blocks,
            "help": "freeze the efficientnet stem and its first N blocks (0 for alexnet)",
        },
    ),
    ("--init", {"default": _TRAIN.init, "help": "start from this checkpoint's weights (same model config)"}),
    (
        "--init-seed",
        {"type": int, "default": _TRAIN.init_seed, "help": "seed of the fresh weights (default: --seed); soup members"},
    ),
    ("--precision", {"default": _TRAIN.precision, "choices": PRECISIONS, "help": "bf16: CPU autocast (measure first)"}),
    ("--no-channels-last", {"action": "store_true", "help": "contiguous tensors (channels_last is faster here)"}),
    # the views
    ("--views", {"type": int, "default": _TRAIN.views, "help": "augmented views per training image per epoch"}),
    ("--max-translation", {"type": float, "default": _TRAIN.max_translation, "help": "augmentation shift, pixels"}),
    ("--max-rotation", {"type": float, "default": _TRAIN.max_rotation_deg, "help": "augmentation rotation, degrees"}),
    (
        "--depth-dropout",
        {"type": float, "default": _TRAIN.depth_dropout, "help": "probability a training view loses its depth"},
    ),
    (
        "--depth-cutout",
        {
            "type": float,
            "default": _TRAIN.depth_cutout,
            "help": "probability a view with depth loses it around a grasp",
        },
    ),
    (
        "--view-size",
        {
            "type": int,
            "default": _TRAIN.view_size,
            "help": "side of the RGB-D training views in network px at the serving scale, a multiple of 32 up to "
            "1.5x the input size (0: the input size); wider views show a whole frame's surroundings (dense head)",
        },
    ),
    # mixed batches (training.mixing): no forgetting of the crops while fine-tuning on RGB-D
    (
        "--mix",
        {"nargs": "*", "default": _TRAIN.mix, "help": "datasets drawn into every batch (e.g. crops:PATH)"},
    ),
    ("--mix-fraction", {"type": float, "default": _TRAIN.mix_fraction, "help": "fraction of every batch from --mix"}),
    # the run
    ("--validate", {"default": _TRAIN.validate, "choices": VALIDATE, "help": "validate every epoch or only the last"}),
    ("--val-no-depth", {"action": "store_true", "help": "validate with depth removed (an RGB-only camera)"}),
    ("--workers", {"type": int, "default": _TRAIN.workers, "help": "data loader processes (0: the main process)"}),
    ("--threads", {"type": int, "default": _TRAIN.threads, "help": "torch threads (0: every core)"}),
    ("--seed", {"type": int, "default": _TRAIN.seed}),
    ("--no-progress", {"action": "store_true"}),
    ("--no-plot", {"action": "store_true"}),
)

#: every option :func:`add_train_args` knows
OPTIONS = tuple(option for option, _ in _FLAGS)


def add_train_args(
    parser: argparse.ArgumentParser,
    only: Collection[str] | None = None,
    skip: Collection[str] = (),
    rename: Mapping[str, str] | None = None,
    help: Mapping[str, str] | None = None,
) -> None:
    """Add the training flags (``only`` these options, less ``skip``) to ``parser``.

    ``rename`` maps an option to the string the parser uses instead (its ``dest`` follows the new name);
    ``help`` replaces the help text of some options.
    """
    unknown = sorted((set(only or ()) | set(skip) | set(rename or {}) | set(help or {})) - set(OPTIONS))
    if unknown:
        raise ValueError(f"unknown training options {unknown}; valid options: {', '.join(OPTIONS)}")
    for option, kwargs in _FLAGS:
        if (only is not None and option not in only) or option in skip:
            continue
        kw = dict(kwargs)
        if help and option in help:
            kw["help"] = help[option]
        if isinstance(kw.get("default"), list):
            kw["default"] = list(kw["default"])  # each parser its own: a parsed list is never the default's
        parser.add_argument((rename or {}).get(option, option), **kw)


# namespace attribute -> (config field, turns the flag into the field's value)
_TRAIN_FROM_ARGS: dict[str, tuple[str, Any]] = {
    "max_rotation": ("max_rotation_deg", float),
    "no_progress": ("progress", lambda v: not v),
    "no_plot": ("plot", lambda v: not v),
    "no_channels_last": ("channels_last", lambda v: not v),
    "val_no_depth": ("val_depth", lambda v: not v),
}


def train_config_from_args(args: argparse.Namespace, **overrides: Any) -> TrainConfig:
    """The :class:`TrainConfig` of ``args`` (fields it has no flag for keep their defaults), then ``overrides``."""
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    values: dict[str, Any] = {}
    for name, value in vars(args).items():
        field_name, convert = _TRAIN_FROM_ARGS.get(name, (name, None))
        if field_name in fields:
            values[field_name] = convert(value) if convert is not None else value
    for name in ("data", "val_data", "mix"):
        if name in values:
            values[name] = list(values[name])
    return TrainConfig(**{**values, **overrides})


def model_config_from_args(args: argparse.Namespace, **overrides: Any) -> ModelConfig:
    """The :class:`ModelConfig` of ``args`` (no classes: the caller knows the categories), then ``overrides``."""
    values = dataclasses.asdict(RECIPE_MODEL)
    values.update({k: v for k, v in vars(args).items() if k in values and k != "pretrained"})
    values["fc_sizes"] = list(values["fc_sizes"])
    values["num_classes"] = 0
    values["pretrained"] = not getattr(args, "no_pretrained", False)
    return ModelConfig(**{**values, **overrides})


def check_backbone_options(model: ModelConfig, cfg: TrainConfig) -> None:
    """Refuse, before any data loads, options the backbone cannot take (the defaults are an efficientnet's)."""
    if not model.backbone.startswith("efficientnet") and cfg.freeze_blocks > 0:
        raise ValueError(
            f"--freeze-blocks {cfg.freeze_blocks} freezes efficientnet blocks; the {model.backbone} backbone has "
            "none: pass --freeze-blocks 0"
        )
