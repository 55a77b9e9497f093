"""grasp-train on real (synthetic-generated) files: the loss falls, 4 images are overfit, checkpoints resume exactly."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from training.data.augment import AugmentConfig
from training.data.cornell import find_cornell
from training.data.records import GraspRecord
from training.data.synthetic import generate
from training.evaluation import evaluate
from training.features import cache_features, feature_batches
from training.loop import TrainConfig, fit, train_one_epoch
from training.losses import LossWeights, grasp_loss
from training.models import ModelConfig, build_head, build_model, load_checkpoint, read_checkpoint
from training.optim import freeze, make_optimizer
from training.train import get_args_parser, main
from training.views import GraspViews, collate, load_samples


@pytest.fixture(scope="module")
def synth4(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synth4")
    generate(root, n=4, seed=0, progress=False)
    return root


@pytest.fixture(scope="module")
def records4(synth4: Path) -> list[GraspRecord]:
    recs = find_cornell(synth4, source="synthetic")
    assert len(recs) == 4
    return recs


def tiny_alexnet(head: str = "direct", size: int = 64) -> ModelConfig:
    return ModelConfig(
        backbone="alexnet", head=head, input_size=size, alexnet_width=0.25, fc_sizes=[64, 64], pretrained=False
    )


def test_short_run_lowers_the_loss_and_writes_its_files(records4: list[GraspRecord], tmp_path: Path) -> None:
    # Not the recipe's fine-tuning (a frozen part of the encoder, a slower encoder, depth dropout): from scratch.
    scratch = {"freeze_blocks": 0, "backbone_lr_scale": 1.0, "depth_dropout": 0.0, "weight_decay": 1e-3}
    cfg = TrainConfig(out=str(tmp_path), epochs=4, batch_size=4, lr=2e-3, views=8, progress=False, **scratch)
    last = fit(tiny_alexnet(), cfg, records4, records4[:2], [])
    history = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [h["epoch"] for h in history] == [1, 2, 3, 4]
    assert history[-1]["train_loss"] < history[0]["train_loss"]
    assert last["epoch"] == 4
    # The logged validation accuracy is the rectangle metric of the saved model on the validation views.
    model, _ = load_checkpoint(tmp_path / "last.pt")
    views = GraspViews(load_samples(records4[:2]), tiny_alexnet().preprocess_spec(), [], train=False)
    ev = evaluate(model, torch.utils.data.DataLoader(views, batch_size=2, collate_fn=collate), "direct", 64, [])
    assert last["val_grasp_accuracy"] == ev["grasp_accuracy"] and last["val_images"] == 2
    assert history[0]["train_images_per_s"] > 0
    for name in ("last.pt", "best.pt", "curves.png"):
        assert (tmp_path / name).stat().st_size > 0
    ck = read_checkpoint(tmp_path / "last.pt")
    assert ck["epoch"] == 4 and ck["preprocess"]["input_size"] == 64
    assert set(ck) >= {"model", "config", "preprocess", "categories", "epoch", "optimizer", "metrics", "data"}


def test_overfits_four_images_to_a_perfect_score(records4: list[GraspRecord]) -> None:
    # Frozen pretrained backbone, MultiGrasp head trained on cached features of the test-time views.
    torch.manual_seed(0)
    mcfg = ModelConfig(head="multigrasp", input_size=96, grid=3, head_channels=32, dropout=0.0)
    model = build_model(mcfg)
    freeze(model.backbone)
    views = GraspViews(load_samples(records4), mcfg.preprocess_spec(), [], train=False)
    cache = cache_features(model.backbone, views)
    head = build_head(mcfg, int(cache.feats.shape[1]), int(cache.feats.shape[2]))
    opt = make_optimizer(head.parameters(), TrainConfig(lr=3e-3, optimizer="adamw", weight_decay=0.0))
    gen = torch.Generator().manual_seed(0)
    first = None
    for epoch in range(120):
        m = train_one_epoch(
            head, feature_batches(cache, 4, True, gen), opt, "multigrasp", 96, LossWeights(), gen, epoch
        )
        first = first or m["train_loss"]
    ev = evaluate(head, feature_batches(cache, 4, False), "multigrasp", 96, [])
    assert ev["images"] == 4
    assert ev["correct"] == [True] * 4, ev
    assert m["train_loss"] < 0.2 * first


def test_resume_continues_at_the_next_epoch_with_the_same_optimizer_state(synth4: Path, tmp_path: Path) -> None:
    common = [
        "--data", f"cornell:{synth4}", "--val-data", f"cornell:{synth4}", "--backbone", "alexnet",
        "--alexnet-width", "0.25", "--fc-sizes", "32", "32", "--input-size", "64", "--batch-size", "4",
        "--optimizer", "adamw", "--lr", "1e-3", "--schedule", "constant", "--views", "2", "--no-progress", "--no-plot",
        "--head", "direct", "--freeze-blocks", "0",
    ]  # fmt: skip
    # A constant learning rate: a cosine schedule over --epochs 1 would be a different run from one over 2.
    parser = get_args_parser()
    main(parser.parse_args([*common, "--epochs", "2", "--out", str(tmp_path / "straight")]))
    main(parser.parse_args([*common, "--epochs", "1", "--out", str(tmp_path / "resumed")]))
    one = read_checkpoint(tmp_path / "resumed" / "last.pt")
    assert one["epoch"] == 1
    main(
        parser.parse_args(
            [
                *common,
                "--epochs",
                "2",
                "--out",
                str(tmp_path / "resumed"),
                "--resume",
                str(tmp_path / "resumed" / "last.pt"),
            ]
        )
    )
    a = read_checkpoint(tmp_path / "straight" / "last.pt")
    b = read_checkpoint(tmp_path / "resumed" / "last.pt")
    assert b["epoch"] == 2
    history = [json.loads(line)["epoch"] for line in (tmp_path / "resumed" / "metrics.jsonl").read_text().splitlines()]
    assert history == [1, 2]
    # The resumed run saw the optimizer state of epoch 1: AdamW's step count and moments continue.
    steps = {int(s["step"]) for s in b["optimizer"]["state"].values()}
    steps_one = {int(s["step"]) for s in one["optimizer"]["state"].values()}
    assert steps == {2 * next(iter(steps_one))}
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=1e-5, atol=1e-6)
    for k, st in a["optimizer"]["state"].items():
        torch.testing.assert_close(st["exp_avg"], b["optimizer"]["state"][k]["exp_avg"], rtol=1e-5, atol=1e-7)
    model, _ = load_checkpoint(tmp_path / "resumed" / "best.pt")
    assert not model.training


def test_non_finite_loss_stops_with_a_clear_message(synth4: Path, tmp_path: Path) -> None:
    args = get_args_parser().parse_args(
        ["--data", f"cornell:{synth4}", "--val-data", f"cornell:{synth4}", "--backbone", "alexnet",
         "--alexnet-width", "0.25", "--fc-sizes", "32", "32", "--input-size", "64", "--batch-size", "2",
         "--optimizer", "sgd", "--lr", "1e12", "--views", "4", "--epochs", "1", "--out", str(tmp_path),
         "--no-progress", "--no-plot", "--head", "direct", "--freeze-blocks", "0"]
    )  # fmt: skip
    with pytest.raises(SystemExit, match=r"training stopped: the loss is (nan|inf)"):
        main(args)


def test_wrong_choices_list_the_valid_ones() -> None:
    with pytest.raises(ValueError, match="sgd, adamw"):
        TrainConfig(optimizer="lbfgs")
    with pytest.raises(SystemExit):
        get_args_parser().parse_args(["--data", "x", "--head", "yolo"])
    with pytest.raises(ValueError, match="depth_cutout is a probability"):
        TrainConfig(depth_cutout=1.5)
    with pytest.raises(ValueError, match="depth_dropout is a probability"):
        TrainConfig(depth_dropout=-0.1)


def test_training_views_are_drawn_per_epoch_and_view(records4: list[GraspRecord]) -> None:
    spec = tiny_alexnet().preprocess_spec()
    samples = load_samples(records4[:1])
    train = GraspViews(samples, spec, [], True, views=2, seed=0, augment_cfg=AugmentConfig())
    test = GraspViews(samples, spec, [], False)
    img_a, corners_a, _ = train.view(0)
    img_b, _, _ = train.view(1)
    img_t, corners_t, _ = test.view(0)
    assert img_a.shape == img_t.shape == (64, 64, 3)
    assert not np.array_equal(img_a, img_b) and not np.allclose(corners_a.mean(1)[0], corners_t.mean(1)[0])
    train.epoch = 1
    assert not np.array_equal(train.view(0)[0], img_a)  # a new epoch draws new views


def test_dense_head_overfits_four_images(records4: list[GraspRecord]) -> None:
    # Frozen pretrained encoder (eval mode), the dense decoder trained on the test-time views: every image's
    # top grasp (the quality map's highest peak, decoded by the service's own decoder) must become correct.
    torch.manual_seed(0)
    mcfg = ModelConfig(head="dense", input_size=96, head_channels=32)
    model = build_model(mcfg)
    freeze(model.backbone)
    model.backbone.eval()
    views = GraspViews(load_samples(records4), mcfg.preprocess_spec(), [], train=False)
    batch = next(iter(torch.utils.data.DataLoader(views, batch_size=4, collate_fn=collate)))
    with torch.no_grad():  # a frozen encoder in eval mode gives the same features every step: compute them once
        feats = model.backbone(batch.x)
    opt = make_optimizer(model.head.parameters(), TrainConfig(lr=5e-3, optimizer="adamw", weight_decay=0.0))
    model.head.train()
    losses = []
    for _ in range(150):
        loss, _parts = grasp_loss("dense", model.head(feats), batch.gt, batch.count, None, 96)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.3 * losses[0]
    ev = evaluate(model, [batch], "dense", 96, [])
    assert ev["images"] == 4
    assert ev["correct"] == [True] * 4, ev


def test_init_moves_the_encoder_across_grasp_heads(tmp_path: Path) -> None:
    from training.loop import init_from

    src = build_model(tiny_alexnet("multigrasp"))
    path = tmp_path / "src.pt"
    torch.save({"model": src.state_dict(), "config": src.cfg.to_dict()}, path)
    dst = build_model(tiny_alexnet("direct"))
    before = {k: v.clone() for k, v in dst.state_dict().items()}
    init_from(dst, str(path))
    after, theirs = dst.state_dict(), src.state_dict()
    encoder = [k for k in after if k.startswith("backbone.")]
    assert encoder and all(torch.equal(after[k], theirs[k]) for k in encoder)
    # The direct head has no counterpart there: it keeps its own fresh weights.
    assert all(torch.equal(after[k], before[k]) for k in after if k.startswith("head."))
    other = build_model(tiny_alexnet("direct", size=96))
    with pytest.raises(SystemExit, match="encoder differs from this run's in \\['input_size'\\]"):
        init_from(other, str(path))


def test_init_keeps_the_class_head_only_for_the_same_categories(tmp_path: Path) -> None:
    from training.loop import init_from

    cfg = ModelConfig(head="dense", input_size=64, head_channels=16, pretrained=False, num_classes=3)
    src = build_model(cfg)
    path = tmp_path / "src.pt"
    torch.save({"model": src.state_dict(), "config": src.cfg.to_dict(), "categories": ["a", "b", "c"]}, path)
    theirs = src.state_dict()
    for categories, kept in ((["a", "b", "c"], True), (["c", "b", "a"], False), ([], False)):
        dst = build_model(cfg)
        init_from(dst, str(path), categories)
        # (the convolutions' and the linear layer's weights: a fresh batch norm's are ones, as the source's)
        cls = [k for k, v in dst.state_dict().items() if ".classify." in k and v.ndim > 1]
        assert cls and all(torch.equal(dst.state_dict()[k], theirs[k]) == kept for k in cls), categories


def test_init_allows_another_depth_mode_and_the_checkpoint_keeps_its_own(tmp_path: Path) -> None:
    from training.loop import init_from

    src = build_model(tiny_alexnet("direct"))
    path = tmp_path / "src.pt"
    torch.save({"model": src.state_dict(), "config": src.cfg.to_dict()}, path)
    cfg = dataclasses.replace(tiny_alexnet("direct"), depth_mode="table")
    dst = build_model(cfg)
    init_from(dst, str(path))  # an RGB-only pretraining fine-tuned with another depth encoding
    assert all(torch.equal(dst.state_dict()[k], v) for k, v in src.state_dict().items())
    assert cfg.preprocess_spec().depth_mode == "table"


def test_mix_keeps_crop_views_in_every_batch_and_their_categories(tmp_path: Path) -> None:
    from tests.conftest import CORNELL, CROPS

    if not (CORNELL / "01").is_dir() or not (CROPS / "02").is_dir():
        pytest.skip("real Cornell and cornell-crops data needed")
    out = tmp_path / "mix"
    args = get_args_parser().parse_args(
        ["--data", f"cornell[8]:{CORNELL}", "--mix", f"crops[24]:{CROPS}", "--mix-fraction", "0.5",
         "--backbone", "efficientnet_lite1", "--head", "dense", "--classify", "--input-size", "64",
         "--head-channels", "16", "--epochs", "1", "--batch-size", "8", "--val-fraction", "0", "--freeze-blocks", "8",
         "--depth-dropout", "0.5", "--threads", "2", "--no-progress", "--no-plot", "--out", str(out)]
    )  # fmt: skip
    metrics = main(args)
    ck = read_checkpoint(out / "last.pt")
    assert ck["data"]["mix_images"] == 24 and ck["data"]["mix_datasets"] == [f"crops[24]:{CROPS}"]
    assert ck["train"]["mix_fraction"] == 0.5 and ck["train"]["depth_dropout"] == 0.5
    # The class head knows the crops' categories too (Cornell's 8 are among cornell-crops' 15).
    from training.data.categories import CATEGORIES
    from training.data.sources import parse_source

    main_cats = {r.category for r in parse_source(f"cornell[8]:{CORNELL}")}
    mix_cats = {r.category for r in parse_source(f"crops[24]:{CROPS}")}
    # (all 15, in their one order, whichever of them these images hold: training.data.categories)
    assert ck["categories"] == list(CATEGORIES) and main_cats | mix_cats <= set(CATEGORIES) and mix_cats - main_cats
    assert ck["config"]["num_classes"] == len(ck["categories"])
    assert metrics["train_class"] > 0 and np.isfinite(metrics["train_loss"])
    model, _ = load_checkpoint(out / "last.pt")
    assert model.cfg.backbone == "efficientnet_lite1"
    with torch.no_grad():
        res = model(torch.zeros(1, 3, 64, 96))
    assert tuple(res["class_map"].shape) == (1, len(ck["categories"]), 16, 24)


def test_mix_fraction_that_leaves_no_room_is_refused() -> None:
    with pytest.raises(ValueError, match="at least one view of each source"):
        TrainConfig(mix=["crops:x"], mix_fraction=0.01, batch_size=8)
