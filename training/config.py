"""The options of one training run (:class:`TrainConfig`) and the valid values of its choices.

The defaults are the bundled model's recipe (``make default-model``, :mod:`export.default_model`; its card's
``training`` section): AdamW at 1e-3 with weight decay 1e-4, the encoder at 0.3 of that rate with its stem and
first 3 blocks frozen, batches of 16, 3 augmented views per image, depth dropped from 30 % of the views.
``grasp-train`` and ``grasp-cv`` read their flag defaults from here (:mod:`training.args`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from training.data.augment import AugmentConfig

OPTIMIZERS = ("sgd", "adamw")
SCHEDULES = ("cosine", "constant")
PRECISIONS = ("fp32", "bf16")
VALIDATE = ("every", "last")


@dataclass
class TrainConfig:
    """Options of one training run (everything but the model's own config)."""

    data: list[str] = field(default_factory=list)
    val_data: list[str] = field(default_factory=list)
    val_fraction: float = 0.2
    out: str = "runs/train"
    epochs: int = 30
    batch_size: int = 16
    lr: float = 1e-3  # the paper's was 5e-4 (SGD); the recipe fine-tunes a pretrained encoder with AdamW
    weight_decay: float = 1e-4  # the paper's was 1e-3
    optimizer: str = "adamw"
    momentum: float = 0.9
    schedule: str = "cosine"
    views: int = 3  # augmented views of every training image per epoch
    max_translation: float = 50.0
    max_rotation_deg: float = 180.0
    freeze_backbone: bool = False
    # On 2 cores a loader process steals the cores the convolutions use; 0 was fastest there.
    workers: int = 0
    threads: int = 0  # 0: every core
    seed: int = 0
    # The seed of the fresh weights (a head --init does not supply); None: ``seed``. Soup members share it, so
    # that their fresh class heads start alike and their average is a model, not a blur of unrelated heads.
    init_seed: int | None = None
    progress: bool = True
    plot: bool = True
    heatmap_weight: float = 1.0
    class_weight: float = 1.0
    backbone_lr_scale: float = 0.3  # the encoder's learning rate relative to lr (fine-tuning: below 1)
    precision: str = "fp32"  # or "bf16" (CPU autocast); bench/train_bench.py measures both
    channels_last: bool = True  # measured faster for convolutions on this CPU
    freeze_blocks: int = 3  # freeze the encoder stem and its first N blocks (efficientnet only; 0: none)
    init: str = ""  # checkpoint whose weights start the run (its config must match), e.g. a pretrained model
    depth_dropout: float = 0.3  # probability that a training view loses its depth
    depth_cutout: float = 0.0  # probability that a view with depth loses it around one grasp (augment.cut_depth)
    validate: str = "every"  # "every" epoch, or only after the "last"
    val_depth: bool = True  # False: validate as a camera without depth (every view's depth removed)
    # Mixed batches (training.mixing): every batch draws mix_fraction of its views from these sources.
    mix: list[str] = field(default_factory=list)
    mix_fraction: float = 0.5
    # Side (network px) of the RGB-D training views, at the serving scale (0: the model's input size). Wider
    # views show what a whole frame shows around the object (the table's edges, the floor, other things), which
    # the default crop never does; the crops (already views) and validation stay at the input size.
    view_size: int = 0

    def __post_init__(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"unknown optimizer {self.optimizer!r}; valid optimizers: {', '.join(OPTIMIZERS)}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"unknown schedule {self.schedule!r}; valid schedules: {', '.join(SCHEDULES)}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"unknown precision {self.precision!r}; valid precisions: {', '.join(PRECISIONS)}")
        if self.validate not in VALIDATE:
            raise ValueError(f"unknown validate {self.validate!r}; valid choices: {', '.join(VALIDATE)}")
        if self.epochs < 1 or self.batch_size < 1 or self.views < 1:
            raise ValueError("epochs, batch_size and views must be at least 1")
        if self.freeze_blocks < 0:
            raise ValueError(f"freeze_blocks is a number of encoder blocks: at least 0, got {self.freeze_blocks}")
        if self.mix:
            from training.mixing import mix_per_batch

            mix_per_batch(self.batch_size, self.mix_fraction)  # raises, saying why, where a batch cannot mix
        if self.view_size < 0 or self.view_size % 32:
            raise ValueError(f"view_size must be 0 or a multiple of 32 (the encoder's stride), got {self.view_size}")
        for name in ("depth_dropout", "depth_cutout"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} is a probability: between 0 and 1, got {getattr(self, name)}")

    @property
    def augment(self) -> AugmentConfig:
        return AugmentConfig(
            max_translation=self.max_translation,
            max_rotation=math.radians(self.max_rotation_deg),
            depth_dropout=self.depth_dropout,
            depth_cutout=self.depth_cutout,
        )
