"""``grasp-train``: train a grasp detector (Redmon & Angelova 2015) and write checkpoints, metrics and curves.

Writes into ``--out``:

* ``metrics.jsonl``: one JSON object per epoch (train loss terms, throughput,
  validation rectangle-metric accuracy, classification accuracy, time);
* ``last.pt`` every epoch and ``best.pt`` at the best validation accuracy, each
  written atomically (:func:`training.models.save_checkpoint`): a plain dict of
  ``model`` (state_dict), ``config``, ``preprocess``, ``categories``, ``epoch``
  (epochs completed), ``optimizer``, ``metrics``, ``data`` and ``train``;
* ``curves.png``: loss and validation accuracy against epochs.

``--resume out/last.pt`` rebuilds the model from the checkpoint's config and
continues at the next epoch with the same optimizer state. Augmentation draws
come from ``(seed, epoch, index)`` so a resumed run sees the same views as an
uninterrupted one. Under ``torchrun`` every process is one rank of a data-parallel run
(:mod:`training.distributed`; rank 0 writes the files).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shlex
import sys
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from service.decode import HEADS, decode_categories, decode_grasps
from service.geometry import corners_to_params, is_correct
from service.preprocess import PreprocessSpec, normalize
from training.data.augment import AugmentConfig, augment, test_view
from training.data.records import GraspRecord, Sample, load_sample
from training.distributed import DEBUG_DIR_ENV, World, current, main_first, process_group, state_checksum
from training.losses import LossWeights, grasp_loss
from training.models import BACKBONES, GraspNet, ModelConfig, build_model, read_checkpoint, save_checkpoint

OPTIMIZERS = ("sgd", "adamw")
SCHEDULES = ("cosine", "constant")


class NonFiniteLossError(RuntimeError):
    """The training loss became NaN or infinite."""


@dataclass
class TrainConfig:
    """Options of one training run (everything but the model's own config)."""

    data: list[str] = field(default_factory=list)
    val_data: list[str] = field(default_factory=list)
    val_fraction: float = 0.2
    out: str = "runs/train"
    epochs: int = 30
    batch_size: int = 32
    lr: float = 5e-4  # the paper's
    weight_decay: float = 1e-3  # the paper's
    optimizer: str = "sgd"
    momentum: float = 0.9
    schedule: str = "cosine"
    views: int = 1  # augmented views of every training image per epoch
    max_translation: float = 50.0
    max_rotation_deg: float = 180.0
    freeze_backbone: bool = False
    # On 2 cores a loader process steals the cores the convolutions use; 0 was fastest there.
    workers: int = 0
    threads: int = 0  # 0: every core
    seed: int = 0
    progress: bool = True
    plot: bool = True
    heatmap_weight: float = 1.0
    class_weight: float = 1.0

    def __post_init__(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"unknown optimizer {self.optimizer!r}; valid optimizers: {', '.join(OPTIMIZERS)}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"unknown schedule {self.schedule!r}; valid schedules: {', '.join(SCHEDULES)}")
        if self.epochs < 1 or self.batch_size < 1 or self.views < 1:
            raise ValueError("epochs, batch_size and views must be at least 1")

    @property
    def augment(self) -> AugmentConfig:
        return AugmentConfig(max_translation=self.max_translation, max_rotation=math.radians(self.max_rotation_deg))


# --------------------------------------------------------------------------- data


def categories_of(records: Iterable[GraspRecord]) -> list[str]:
    """Sorted known categories: the class index order of a classification head."""
    return sorted({r.category for r in records if r.category})


class GraspViews(Dataset):
    """Network-ready views of loaded samples.

    ``train``: ``views`` random augmented views of every sample per epoch
    (index ``i`` is view ``i // n`` of sample ``i % n``), drawn from
    ``(seed, epoch, i)``; otherwise the test-time centre crop of every sample.
    An item is ``(x (C, S, S) float32, corners (M, 4, 2) network px, label)``,
    ``label`` the category index or -1.
    """

    def __init__(
        self,
        samples: Sequence[Sample],
        spec: PreprocessSpec,
        categories: Sequence[str],
        train: bool,
        views: int = 1,
        seed: int = 0,
        augment_cfg: AugmentConfig | None = None,
    ) -> None:
        self.samples = list(samples)
        self.spec = spec
        self.index = {c: i for i, c in enumerate(categories)}
        self.train = train
        self.views = views if train else 1
        self.seed = seed
        self.epoch = 0
        self.augment_cfg = augment_cfg or AugmentConfig()

    def __len__(self) -> int:
        return len(self.samples) * self.views

    def view(self, i: int) -> tuple[np.ndarray, np.ndarray, int]:
        """``(uint8 (S, S, C) image, (M, 4, 2) corners, label)`` of item ``i``."""
        s = self.samples[i % len(self.samples)]
        if self.train:
            rng = np.random.default_rng([self.seed, self.epoch, i])
            img, corners = augment(s, rng, self.spec, self.augment_cfg)
        else:
            img, corners = test_view(s, self.spec)
        cat = s.record.category
        return img, corners, self.index.get(cat, -1) if cat else -1

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray, int]:
        img, corners, label = self.view(i)
        return normalize(img, self.spec), corners, label


@dataclass
class Batch:
    """A collated batch: ``x (N, ...)``, ``corners`` list of ``(M_i, 4, 2)`` arrays, padded ``gt (N, M, 5)`` grasps
    ``[x, y, theta, h, w]`` in network px with ``count (N,)`` valid rows, ``labels (N,)`` (-1 unknown)."""

    x: torch.Tensor
    corners: list[np.ndarray]
    gt: torch.Tensor
    count: torch.Tensor
    labels: torch.Tensor


def collate(items: Sequence[tuple[Any, np.ndarray, int]]) -> Batch:
    xs = [torch.as_tensor(x) for x, _, _ in items]
    corners = [np.asarray(c, dtype=np.float64).reshape(-1, 4, 2) for _, c, _ in items]
    m = max(1, max(len(c) for c in corners))
    gt = torch.zeros((len(items), m, 5), dtype=torch.float32)
    for i, c in enumerate(corners):
        if len(c):
            gt[i, : len(c)] = torch.from_numpy(corners_to_params(c)).float()
    count = torch.tensor([len(c) for c in corners], dtype=torch.long)
    labels = torch.tensor([lab for _, _, lab in items], dtype=torch.long)
    return Batch(torch.stack(xs), corners, gt, count, labels)


def load_samples(records: Sequence[GraspRecord], progress: bool = False) -> list[Sample]:
    from tqdm import tqdm

    return [load_sample(r) for r in tqdm(records, desc="loading", disable=not progress, leave=False)]


def split_records(
    records: Sequence[GraspRecord], fraction: float, seed: int
) -> tuple[list[GraspRecord], list[GraspRecord]]:
    """Hold out ``fraction`` of the objects (all images of an object on one side) for validation."""
    groups = sorted({r.group for r in records})
    rng = np.random.default_rng(seed)
    n_val = round(len(groups) * fraction)
    if fraction > 0 and len(groups) > 1:
        n_val = min(max(n_val, 1), len(groups) - 1)
    val_groups = {groups[i] for i in rng.permutation(len(groups))[:n_val]}
    return [r for r in records if r.group not in val_groups], [r for r in records if r.group in val_groups]


# --------------------------------------------------------------------------- one epoch, evaluation


def check_finite(loss: torch.Tensor, where: str, world: World | None = None) -> None:
    """Raise :class:`NonFiniteLossError` on a NaN or inf loss; with ``world``, on any rank's (every rank raises)."""
    if world is not None:
        loss = world.mean(loss)
    if not torch.isfinite(loss):
        raise NonFiniteLossError(
            f"training stopped: the loss is {float(loss.detach())} at {where}. "
            "Lower --lr, check the data (grasps with NaN or huge sizes), or resume from an earlier checkpoint."
        )


def train_one_epoch(
    module: nn.Module,
    batches: Iterable[Batch],
    optimizer: torch.optim.Optimizer,
    head: str,
    input_size: int,
    weights: LossWeights,
    generator: torch.Generator,
    epoch: int,
    scheduler: Any = None,
    progress: Any = None,
    frozen: nn.Module | None = None,
    world: World | None = None,
) -> dict[str, float]:
    """One pass over ``batches`` with ``module`` (a whole model, or a head on cached features).

    ``frozen`` (a frozen backbone) stays in eval mode, so its BatchNorm statistics stay ImageNet's.
    ``world`` (data-parallel training) checks every step's loss on all ranks at once.
    Returns this process's mean of every loss term and its throughput in images per second.
    """
    module.train()
    if frozen is not None:
        frozen.eval()
    sums: dict[str, float] = {}
    n_seen, t0 = 0, time.perf_counter()
    for step, b in enumerate(batches):
        out = module(b.x)
        loss, parts = grasp_loss(head, out, b.gt, b.count, b.labels, input_size, weights, generator)
        check_finite(loss, f"epoch {epoch}, step {step}", world)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if scheduler is not None:
            scheduler.step()
        n = b.x.shape[0]
        n_seen += n
        for k, v in parts.items():
            sums[k] = sums.get(k, 0.0) + v * n
        if progress is not None:
            rate = n_seen / max(time.perf_counter() - t0, 1e-9)
            progress.set_postfix(loss=f"{parts['loss']:.4f}", img_s=f"{rate:.1f}")
            progress.update(n)
    elapsed = time.perf_counter() - t0
    metrics = {f"train_{k}": v / max(n_seen, 1) for k, v in sums.items()}
    metrics["train_images_per_s"] = n_seen / max(elapsed, 1e-9)
    return metrics


@torch.no_grad()
def predict(module: nn.Module, batches: Iterable[Batch]) -> Iterator[tuple[Batch, dict[str, np.ndarray]]]:
    """Eval-mode outputs of every batch as numpy."""
    module.eval()
    for b in batches:
        out = module(b.x)
        yield b, {k: v.float().numpy() for k, v in out.items()}


def evaluate(
    module: nn.Module, batches: Iterable[Batch], head: str, input_size: int, categories: Sequence[str]
) -> dict[str, Any]:
    """Rectangle metric on the top-ranked grasp, and classification accuracy where labels are known.

    Returns ``{"images", "grasp_accuracy", "class_accuracy" (None without labels or head),
    "correct" (per image, in order), "ms_per_image"}``.
    """
    correct: list[bool] = []
    cls_hits: list[bool] = []
    t0 = time.perf_counter()
    for b, out in predict(module, batches):
        for i, gt in enumerate(b.corners):
            params, _ = decode_grasps(head, out["grasp"][i], input_size, top_k=1)
            correct.append(bool(len(gt)) and is_correct(params[0], gt))
            lab = int(b.labels[i])
            if "class_logits" in out and lab >= 0 and categories:
                top = decode_categories(out["class_logits"][i], list(categories), top_k=1)[0][0]
                cls_hits.append(top == categories[lab])
    n = len(correct)
    return {
        "images": n,
        "grasp_accuracy": float(np.mean(correct)) if n else float("nan"),
        "class_accuracy": float(np.mean(cls_hits)) if cls_hits else None,
        "correct": correct,
        "ms_per_image": 1000 * (time.perf_counter() - t0) / max(n, 1),
    }


# --------------------------------------------------------------------------- optimisation


def make_optimizer(params: Iterable[nn.Parameter], cfg: TrainConfig) -> torch.optim.Optimizer:
    params = [p for p in params if p.requires_grad]
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)


def make_scheduler(optimizer: torch.optim.Optimizer, cfg: TrainConfig, steps_per_epoch: int) -> Any:
    total = max(1, cfg.epochs * steps_per_epoch)
    if cfg.schedule == "constant":
        return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: 0.5 * (1 + math.cos(math.pi * min(step, total) / total))
    )


def set_threads(threads: int, world: World | None = None) -> None:
    """``threads`` torch threads, or (0) every core, shared among this machine's ranks."""
    torch.set_num_threads((world or World()).threads(threads))


def freeze(module: nn.Module) -> None:
    for p in module.parameters():
        p.requires_grad_(False)


# --------------------------------------------------------------------------- checkpoints and curves


def make_checkpoint(
    model: GraspNet,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    epoch: int,
    metrics: dict[str, Any],
    categories: Sequence[str],
    spec: PreprocessSpec,
    data: dict[str, Any],
    cfg: TrainConfig,
) -> dict[str, Any]:
    return {
        "model": model.state_dict(),
        "config": model.cfg.to_dict(),
        "preprocess": spec.to_dict(),
        "categories": list(categories),
        "epoch": int(epoch),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict() if scheduler is not None else {},
        "metrics": metrics,
        "data": data,
        "train": dataclasses.asdict(cfg),
    }


def plot_curves(history: Sequence[dict[str, Any]], path: Path) -> None:
    """Loss and validation accuracy against epochs, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [h["epoch"] for h in history]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    a.plot(epochs, [h.get("train_loss", float("nan")) for h in history], marker="o")
    a.set(xlabel="epoch", ylabel="training loss", yscale="log", title="loss")
    b.plot(epochs, [h.get("val_grasp_accuracy", float("nan")) for h in history], marker="o", label="grasp")
    if any(h.get("val_class_accuracy") is not None for h in history):
        b.plot(epochs, [h.get("val_class_accuracy") or float("nan") for h in history], marker="s", label="class")
    b.set(xlabel="epoch", ylabel="validation accuracy", ylim=(0, 1), title="rectangle metric (top-1)")
    b.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def read_history(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


# --------------------------------------------------------------------------- the run


def fit(
    model_cfg: ModelConfig,
    cfg: TrainConfig,
    train_records: Sequence[GraspRecord],
    val_records: Sequence[GraspRecord],
    categories: Sequence[str],
    resume: dict[str, Any] | None = None,
    command: str = "",
) -> dict[str, Any]:
    """Train, validating each epoch; write metrics, checkpoints, curves to ``cfg.out``; return the last metrics.

    Inside a process group (``torchrun``, :mod:`training.distributed`) every rank trains the model wrapped in
    ``DistributedDataParallel`` on its own shard of the views; rank 0 alone validates and writes the files, and
    broadcasts the epoch's metrics (with the best-checkpoint decision) to the others.
    """
    world = current()
    set_threads(cfg.threads, world)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    spec = model_cfg.preprocess_spec()
    model = build_model(model_cfg)
    if cfg.freeze_backbone:
        freeze(model.backbone)
    progress = cfg.progress and world.is_main
    train_ds = GraspViews(
        load_samples(train_records, progress), spec, categories, True, cfg.views, cfg.seed, cfg.augment
    )
    val_ds = GraspViews(load_samples(val_records, progress), spec, categories, False)
    sampler: DistributedSampler[int] | None = None
    shard = len(train_ds)
    if world.enabled:
        # Padded (drop_last=False) so that every view is drawn; each rank gets ceil(len / world_size) of them.
        sampler = DistributedSampler(
            train_ds, num_replicas=world.world_size, rank=world.rank, shuffle=True, seed=cfg.seed, drop_last=False
        )
        shard = len(sampler)
    steps = math.ceil(shard / cfg.batch_size)
    optimizer = make_optimizer(model.parameters(), cfg)
    scheduler = make_scheduler(optimizer, cfg, steps)
    start, best = 1, -1.0
    if resume is not None:
        model.load_state_dict(resume["model"])
        optimizer.load_state_dict(resume["optimizer"])
        if resume.get("scheduler"):
            scheduler.load_state_dict(resume["scheduler"])
        start = int(resume["epoch"]) + 1
        best = float(resume.get("metrics", {}).get("best_val_grasp_accuracy", -1.0))
    data = {
        "datasets": list(cfg.data),
        "val_datasets": list(cfg.val_data),
        "train_images": len(train_records),
        "val_images": len(val_records),
        "command": command,
    }
    weights = LossWeights(heatmap=cfg.heatmap_weight, classification=cfg.class_weight)
    gen = torch.Generator().manual_seed(cfg.seed)
    metrics_path = out / "metrics.jsonl"
    history = [h for h in read_history(metrics_path) if h["epoch"] < start]
    metrics: dict[str, Any] = {}
    # DDP averages the gradients over the ranks in backward; its constructor copies rank 0's weights to all.
    # Frozen parameters are not DDP's (requires_grad False) and every other one gets a gradient (the losses
    # multiply unused outputs by 0), so find_unused_parameters is not needed.
    net: nn.Module = DistributedDataParallel(model) if world.enabled else model
    debug_dir = os.environ.get(DEBUG_DIR_ENV)
    from tqdm import tqdm

    for epoch in range(start, cfg.epochs + 1):
        # Every random draw of an epoch comes from (seed, epoch) (and the rank, for dropout and the loss's
        # picks): a resumed run repeats an uninterrupted one.
        torch.manual_seed(cfg.seed * 100003 + epoch + 1_000_003 * world.rank)
        gen.manual_seed(cfg.seed * 100003 + epoch + 1_000_003 * world.rank)
        train_ds.epoch = epoch
        order: list[int] | None = None
        if sampler is not None:
            sampler.set_epoch(epoch)
            order = list(sampler)  # this rank's shard of the epoch, in the order it is drawn
        loader = DataLoader(
            train_ds,
            batch_size=cfg.batch_size,
            shuffle=order is None,
            sampler=order,
            collate_fn=collate,
            num_workers=cfg.workers,
            generator=torch.Generator().manual_seed(cfg.seed * 7919 + epoch),
            drop_last=shard > cfg.batch_size,
        )
        t0 = time.perf_counter()
        with tqdm(
            total=len(loader) * cfg.batch_size if loader.drop_last else shard,
            desc=f"epoch {epoch}/{cfg.epochs}",
            unit="img",
            disable=not progress,
            leave=False,
        ) as bar:
            local = train_one_epoch(
                net,
                loader,
                optimizer,
                model_cfg.head,
                model_cfg.input_size,
                weights,
                gen,
                epoch,
                scheduler,
                bar,
                frozen=model.backbone if cfg.freeze_backbone else None,
                world=world if world.enabled else None,
            )
        # The logged loss terms are the means over all ranks' images; the throughput is the sum of the ranks'.
        metrics = world.mean_metrics(local, summed=("train_images_per_s",))
        if debug_dir:
            write_debug(Path(debug_dir), world, epoch, model, order, local)
        metrics["epoch"] = epoch
        metrics["lr"] = optimizer.param_groups[0]["lr"]
        if world.is_main:
            metrics = finish_epoch(
                model, val_ds, metrics, best, cfg, model_cfg, categories, spec, data, optimizer, scheduler, t0
            )
            history.append(metrics)
        # Rank 0's metrics (validation, best so far), sent once its files are written: no rank runs ahead of it.
        metrics = world.broadcast(metrics)
        best = metrics["best_val_grasp_accuracy"]
        if progress:
            val = metrics.get("val_grasp_accuracy")
            print(
                f"epoch {epoch}: loss {metrics['train_loss']:.4f}, {metrics['train_images_per_s']:.1f} img/s"
                + (f", val grasp accuracy {val:.3f}" if val is not None else ""),
                file=sys.stderr,
            )
    if cfg.plot and history and world.is_main:
        plot_curves(history, out / "curves.png")
    return metrics


def finish_epoch(
    model: GraspNet,
    val_ds: GraspViews,
    metrics: dict[str, Any],
    best: float,
    cfg: TrainConfig,
    model_cfg: ModelConfig,
    categories: Sequence[str],
    spec: PreprocessSpec,
    data: dict[str, Any],
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    t0: float,
) -> dict[str, Any]:
    """Validate, append to ``metrics.jsonl``, write ``last.pt`` (and ``best.pt`` when it is the best yet)."""
    out = Path(cfg.out)
    if len(val_ds):
        val_loader = DataLoader(val_ds, batch_size=cfg.batch_size, collate_fn=collate, num_workers=0)
        ev = evaluate(model, val_loader, model_cfg.head, model_cfg.input_size, categories)
        metrics["val_grasp_accuracy"] = ev["grasp_accuracy"]
        metrics["val_class_accuracy"] = ev["class_accuracy"]
        metrics["val_images"] = ev["images"]
    score = metrics.get("val_grasp_accuracy", -metrics["train_loss"])
    is_best = score > best
    metrics["best_val_grasp_accuracy"] = max(best, score)
    metrics["seconds"] = time.perf_counter() - t0
    with (out / "metrics.jsonl").open("a") as f:
        f.write(json.dumps(metrics) + "\n")
    ckpt = make_checkpoint(model, optimizer, scheduler, metrics["epoch"], metrics, categories, spec, data, cfg)
    save_checkpoint(out / "last.pt", ckpt)
    if is_best:
        save_checkpoint(out / "best.pt", ckpt)
    return metrics


def write_debug(
    folder: Path, world: World, epoch: int, model: nn.Module, order: list[int] | None, local: dict[str, float]
) -> None:
    """One line per epoch in ``folder/rank{R}.jsonl``: the views this rank drew, its weights' checksum, its loss."""
    folder.mkdir(parents=True, exist_ok=True)
    line = {"epoch": epoch, "indices": order, "checksum": state_checksum(model), "train_loss": local["train_loss"]}
    with (folder / f"rank{world.rank}.jsonl").open("a") as f:
        f.write(json.dumps(line) + "\n")


def get_args_parser(add_help: bool = True) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description="Train a grasp detector (Redmon & Angelova 2015).", add_help=add_help)
    p.add_argument(
        "--data", nargs="+", required=True, help="datasets: cornell:PATH, jacquard:PATH, synthetic:N[:SEED] (several)"
    )
    p.add_argument("--val-data", nargs="*", default=[], help="validation datasets (default: hold out --val-fraction)")
    p.add_argument("--val-fraction", type=float, default=0.2, help="objects held out for validation without --val-data")
    p.add_argument("--out", default="runs/train", help="output folder (checkpoints, metrics.jsonl, curves.png)")
    p.add_argument("--backbone", default="efficientnet_lite0", choices=BACKBONES)
    p.add_argument("--head", default="direct", choices=HEADS)
    p.add_argument("--classify", action="store_true", help="also predict the object category (needs categories)")
    p.add_argument("--grid", type=int, default=7, help="MultiGrasp grid side")
    p.add_argument("--input-size", type=int, default=224)
    p.add_argument("--layout", default="rgd", choices=("rgd", "rgbd"))
    p.add_argument("--no-pretrained", action="store_true", help="random init for efficientnet_lite0")
    p.add_argument("--dropout", type=float, default=0.5)
    p.add_argument("--alexnet-width", type=float, default=1.0, help="channel multiplier of the AlexNet convolutions")
    p.add_argument("--fc-sizes", type=int, nargs=2, default=[4096, 4096], help="AlexNet hidden FC layers")
    p.add_argument("--head-channels", type=int, default=64, help="efficientnet head channels")
    p.add_argument("--freeze-backbone", action="store_true", help="train the head only (backbone frozen, eval mode)")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=5e-4, help="learning rate (paper: 0.0005)")
    p.add_argument("--weight-decay", type=float, default=1e-3, help="weight decay (paper: 0.001)")
    p.add_argument("--optimizer", default="sgd", choices=OPTIMIZERS)
    p.add_argument("--schedule", default="cosine", choices=SCHEDULES)
    p.add_argument("--views", type=int, default=1, help="augmented views per training image per epoch")
    p.add_argument("--max-translation", type=float, default=50.0, help="augmentation shift, pixels")
    p.add_argument("--max-rotation", type=float, default=180.0, help="augmentation rotation, degrees")
    p.add_argument("--workers", type=int, default=0, help="data loader processes (0: augment in the main process)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: every core)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", default=None, help="checkpoint to continue from (its model config wins)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--no-plot", action="store_true")
    return p


def configs_from_args(args: argparse.Namespace) -> tuple[ModelConfig, TrainConfig]:
    cfg = TrainConfig(
        data=list(args.data),
        val_data=list(args.val_data),
        val_fraction=args.val_fraction,
        out=args.out,
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        weight_decay=args.weight_decay,
        optimizer=args.optimizer,
        schedule=args.schedule,
        views=args.views,
        max_translation=args.max_translation,
        max_rotation_deg=args.max_rotation,
        freeze_backbone=args.freeze_backbone,
        workers=args.workers,
        threads=args.threads,
        seed=args.seed,
        progress=not args.no_progress,
        plot=not args.no_plot,
    )
    model_cfg = ModelConfig(
        backbone=args.backbone,
        head=args.head,
        num_classes=0,
        grid=args.grid,
        input_size=args.input_size,
        layout=args.layout,
        pretrained=not args.no_pretrained,
        dropout=args.dropout,
        alexnet_width=args.alexnet_width,
        fc_sizes=list(args.fc_sizes),
        head_channels=args.head_channels,
    )
    return model_cfg, cfg


def main(args: argparse.Namespace) -> dict[str, Any]:
    """``grasp-train``: one process, or (under ``torchrun``) one rank of a data-parallel run."""
    with process_group() as world:
        return run(args, world)


def run(args: argparse.Namespace, world: World) -> dict[str, Any]:
    from training.data.sources import parse_sources

    model_cfg, cfg = configs_from_args(args)
    with main_first(world):  # rank 0 generates synthetic:N data into the cache, the others then read it
        records = parse_sources(cfg.data)
        val_records = parse_sources(cfg.val_data) if cfg.val_data else []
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
        categories = categories_of(train_records) if args.classify else []
        if args.classify and not categories:
            raise SystemExit(
                "--classify needs categories, but no training image has one (Cornell objects.csv has them)"
            )
        model_cfg = dataclasses.replace(model_cfg, num_classes=len(categories))
    command = shlex.join(["grasp-train", *sys.argv[1:]]) if sys.argv else ""
    try:
        return fit(model_cfg, cfg, train_records, val_records, categories, resume, command)
    except NonFiniteLossError as exc:
        raise SystemExit(str(exc)) from None


def cli() -> None:
    main(get_args_parser().parse_args())


if __name__ == "__main__":
    cli()
