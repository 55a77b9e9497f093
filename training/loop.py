"""The training loop: one epoch, validation, checkpoints and metrics (:func:`fit`), on one process or under DDP.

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

import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler

from service.preprocess import PreprocessSpec
from training.config import TrainConfig
from training.curves import plot_curves, read_history
from training.data.records import GraspRecord
from training.distributed import DEBUG_DIR_ENV, World, current, state_checksum
from training.evaluation import evaluate
from training.losses import LossWeights, grasp_loss
from training.mixing import MixedBatches, mixed_loader
from training.models import GraspNet, ModelConfig, build_model, read_checkpoint, save_checkpoint
from training.optim import freeze, make_optimizer, make_scheduler, set_threads
from training.precision import autocast, freeze_encoder_blocks, keep_frozen_eval
from training.views import Batch, GraspViews, collate, collate_sizes, load_samples


class NonFiniteLossError(RuntimeError):
    """The training loss became NaN or infinite."""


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
    batches: Iterable[Batch | list[Batch]],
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
    precision: str = "fp32",
    channels_last: bool = False,
) -> dict[str, float]:
    """One pass over ``batches`` with ``module`` (a whole model, or a head on cached features).

    ``frozen`` (a frozen backbone) stays in eval mode, so its BatchNorm statistics stay ImageNet's.
    ``world`` (data-parallel training) checks every step's loss on all ranks at once.
    Returns this process's mean of every loss term and its throughput in images per second.
    """
    module.train()
    keep_frozen_eval(module)
    if frozen is not None:
        frozen.eval()
    sums: dict[str, float] = {}
    n_seen, t0 = 0, time.perf_counter()
    for step, item in enumerate(batches):
        # A list: one batch per view size (wide frame views beside crop views, training.views.collate_sizes),
        # each run on its own and weighted by its share of the step's views; sizes count in each one's own px.
        groups = item if isinstance(item, list) else [item]
        n = sum(g.x.shape[0] for g in groups)
        loss = torch.zeros(())
        parts: dict[str, float] = {}
        for g in groups:
            x = g.x.contiguous(memory_format=torch.channels_last) if channels_last and g.x.ndim == 4 else g.x
            with autocast(precision):
                out = module(x)
            side = int(g.x.shape[-1]) if isinstance(item, list) else input_size
            g_loss, g_parts = grasp_loss(
                head, out, g.gt, g.count, g.labels, side, weights, generator, size_unit=input_size
            )
            share = g.x.shape[0] / n
            loss = loss + share * g_loss
            for k, v in g_parts.items():
                parts[k] = parts.get(k, 0.0) + share * v
        check_finite(loss, f"epoch {epoch}, step {step}", world)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if scheduler is not None:
            scheduler.step()
        n_seen += n
        for k, v in parts.items():
            sums[k] = sums.get(k, 0.0) + v * n
        if progress is not None:
            rate = n_seen / max(time.perf_counter() - t0, 1e-9)
            progress.set_postfix(epoch=epoch, loss=f"{parts['loss']:.4f}", img_s=f"{rate:.1f}")
            progress.update(n)
    elapsed = time.perf_counter() - t0
    metrics = {f"train_{k}": v / max(n_seen, 1) for k, v in sums.items()}
    metrics["train_images_per_s"] = n_seen / max(elapsed, 1e-9)
    return metrics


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


#: config entries an encoder's weights depend on: they must match for ``--init`` to move the encoder across heads
ENCODER_KEYS = ("backbone", "input_size", "layout", "normalization", "alexnet_width", "lrn")


def init_from(model: GraspNet, path: str, categories: Sequence[str] = ()) -> None:
    """Start ``model`` from the weights of checkpoint ``path``.

    The same network but for the class head: every weight but that head (a model pretrained without
    categories can be fine-tuned with them; that head starts fresh), and that head too where the checkpoint
    was trained on the same ``categories`` in the same order (a class map pretrained on the crops' 209
    objects carries into the fine-tuning). A network with another grasp head
    (e.g. a paper model started from the dense model's pretraining): the encoder alone, the heads fresh.
    """
    init = read_checkpoint(path)
    # depth_mode only changes how depth is encoded into the input: fine-tuning may switch it (the
    # bundled recipe's pretraining is RGB-only, where every mode gives the same empty depth channel).
    ignore = {"pretrained", "num_classes", "depth_mode"}
    mine = {k: v for k, v in model.cfg.to_dict().items() if k not in ignore}
    theirs = {k: v for k, v in init["config"].items() if k not in ignore}
    if mine.get("head") != theirs.get("head"):
        diff = sorted(k for k in ENCODER_KEYS if mine.get(k) != theirs.get(k))
        if diff:
            raise SystemExit(f"--init {path}: its encoder differs from this run's in {diff}")
        state = {k: v for k, v in init["model"].items() if k.startswith("backbone.")}
        missing, unexpected = model.load_state_dict(state, strict=False)
        if unexpected or any(k.startswith("backbone.") for k in missing):
            raise SystemExit(f"--init {path}: encoder weights do not fit (missing {missing}, unexpected {unexpected})")
        print(f"--init {path}: encoder only ({theirs.get('head')} head there, {mine.get('head')} here)", flush=True)
        return
    if mine != theirs:
        diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
        raise SystemExit(f"--init {path}: its model config differs from this run's in {diff}")
    same_classes = bool(categories) and list(init.get("categories") or []) == list(categories)
    state = {k: v for k, v in init["model"].items() if same_classes or ".classify." not in k}
    missing, unexpected = model.load_state_dict(state, strict=False)
    if same_classes:
        print(f"--init {path}: class head kept (the same {len(categories)} categories)", flush=True)
    if unexpected or any(".classify." not in k for k in missing):
        raise SystemExit(f"--init {path}: weights do not fit (missing {missing}, unexpected {unexpected})")


def _start_model(
    model_cfg: ModelConfig, cfg: TrainConfig, resume: dict[str, Any] | None, categories: Sequence[str] = ()
) -> GraspNet:
    """The network as training starts it: built, ``--init`` weights (unless resuming), frozen parts, memory layout."""
    model = build_model(model_cfg)
    if cfg.init and resume is None:
        init_from(model, cfg.init, categories)
    if cfg.freeze_backbone:
        freeze(model.backbone)
    freeze_encoder_blocks(model, cfg.freeze_blocks)
    if cfg.channels_last:
        model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    return model


def _mix_views(
    mix_records: Sequence[GraspRecord],
    train_ds: GraspViews,
    spec: PreprocessSpec,
    categories: Sequence[str],
    cfg: TrainConfig,
    world: World,
    progress: bool,
) -> tuple[GraspViews, MixedBatches] | None:
    """``--mix``: the mix source's views and the batches that draw ``cfg.mix_fraction`` of each from them."""
    if not mix_records:
        return None
    if world.enabled:
        raise SystemExit("--mix is not supported under torchrun: train on one process")
    mix_ds = GraspViews(
        load_samples(mix_records, progress), spec, categories, True, cfg.views, cfg.seed + 1, cfg.augment
    )
    return mix_ds, MixedBatches(len(train_ds), len(mix_ds), cfg.batch_size, cfg.mix_fraction, cfg.seed)


def _epoch_loader(
    train_ds: GraspViews,
    mix: tuple[GraspViews, MixedBatches] | None,
    order: list[int] | None,
    shard: int,
    cfg: TrainConfig,
    epoch: int,
) -> Iterable[Batch | list[Batch]]:
    """One epoch's batches: mixed with the ``--mix`` views, or this rank's shard (``order``) or a shuffle;
    with ``--view-size``, each a list of one batch per view size (:func:`training.views.collate_sizes`)."""
    collate_fn = collate_sizes if cfg.view_size else collate
    if mix is not None:
        return mixed_loader(train_ds, mix[0], mix[1], epoch, collate_fn, cfg.workers)
    return DataLoader(
        train_ds,
        batch_size=cfg.batch_size,
        shuffle=order is None,
        sampler=order,
        collate_fn=collate_fn,
        num_workers=cfg.workers,
        generator=torch.Generator().manual_seed(cfg.seed * 7919 + epoch),
        drop_last=shard > cfg.batch_size,
    )


def fit(
    model_cfg: ModelConfig,
    cfg: TrainConfig,
    train_records: Sequence[GraspRecord],
    val_records: Sequence[GraspRecord],
    categories: Sequence[str],
    resume: dict[str, Any] | None = None,
    command: str = "",
    mix_records: Sequence[GraspRecord] = (),
) -> dict[str, Any]:
    """Train, validating each epoch; write metrics, checkpoints, curves to ``cfg.out``; return the last metrics.

    ``mix_records`` (``cfg.mix``): every batch draws ``cfg.mix_fraction`` of its views from them
    (:mod:`training.mixing`); an epoch is then one pass over ``train_records``.

    Inside a process group (``torchrun``, :mod:`training.distributed`) every rank trains the model wrapped in
    ``DistributedDataParallel`` on its own shard of the views; rank 0 alone validates and writes the files, and
    broadcasts the epoch's metrics (with the best-checkpoint decision) to the others.
    """
    if cfg.view_size and model_cfg.head != "dense":
        raise ValueError(f"--view-size {cfg.view_size}: only the dense head trains on views wider than its input")
    world = current()
    set_threads(cfg.threads, world)
    torch.manual_seed(cfg.seed if cfg.init_seed is None else cfg.init_seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    spec = model_cfg.preprocess_spec()
    model = _start_model(model_cfg, cfg, resume, categories)
    progress = cfg.progress and world.is_main
    train_ds = GraspViews(
        load_samples(train_records, progress),
        spec,
        categories,
        True,
        cfg.views,
        cfg.seed,
        cfg.augment,
        view_size=cfg.view_size,
    )
    val_ds = GraspViews(load_samples(val_records, progress), spec, categories, False, depth=cfg.val_depth)
    sampler: DistributedSampler[int] | None = None
    shard = len(train_ds)
    if world.enabled:
        # Padded (drop_last=False) so that every view is drawn; each rank gets ceil(len / world_size) of them.
        sampler = DistributedSampler(
            train_ds, num_replicas=world.world_size, rank=world.rank, shuffle=True, seed=cfg.seed, drop_last=False
        )
        shard = len(sampler)
    mix = _mix_views(mix_records, train_ds, spec, categories, cfg, world, progress)
    if mix is not None:
        shard = len(mix[1]) * cfg.batch_size
    steps = math.ceil(shard / cfg.batch_size)
    optimizer = make_optimizer(model.parameters(), cfg, backbone=model.backbone.parameters())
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
        "mix_datasets": list(cfg.mix),
        "mix_images": len(mix_records),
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

    # One bar for the whole run, so its ETA is the run's, not the epoch's.
    run_bar = tqdm(total=(cfg.epochs - start + 1) * shard, desc="train", unit="img", disable=not progress)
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
        loader = _epoch_loader(train_ds, mix, order, shard, cfg, epoch)
        t0 = time.perf_counter()
        run_bar.set_description(f"train (epoch {epoch}/{cfg.epochs})")
        n_before = run_bar.n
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
            run_bar,
            frozen=model.backbone if cfg.freeze_backbone else None,
            world=world if world.enabled else None,
            precision=cfg.precision,
            channels_last=cfg.channels_last,
        )
        # drop_last may leave a few views of the epoch undrawn: keep the bar on the epoch boundary.
        run_bar.update(n_before + shard - run_bar.n)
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
    run_bar.close()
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
    if len(val_ds) and (cfg.validate == "every" or metrics["epoch"] == cfg.epochs):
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
