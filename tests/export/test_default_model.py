"""``make default-model``'s stages (export/default_model.py) without training: their arguments."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest


def test_the_depth_warm_up_stage_is_a_valid_grasp_train_run(tmp_path: Path) -> None:
    from export.default_model import get_args_parser as recipe_parser
    from export.default_model import recipe_args, warmup_args
    from training.train import get_args_parser as train_parser

    a = recipe_parser().parse_args(["--warmup-synthetic", "600", "--warmup-crops", "50", "--depth-mode", "table"])
    argv = warmup_args(a, tmp_path / "pretrain" / "last.pt", tmp_path / "crops") + recipe_args(a)
    t = train_parser().parse_args([*argv, "--epochs", str(a.warmup_epochs), "--out", str(tmp_path / "warmup")])
    assert t.data == ["synthetic:600:7", f"crops[50]:{tmp_path / 'crops'}"]
    assert t.init == str(tmp_path / "pretrain" / "last.pt") and t.depth_mode == "table" and t.views == 1
    # The defaults are the recipe docs/accuracy.md's cross-validation and the bundled card measured.
    d = recipe_parser().parse_args([])
    recipe = (d.depth_mode, d.depth_dropout, d.warmup_synthetic, d.warmup_crops, d.synthetic_seed)
    assert recipe == ("table", 0.3, 600, 600, 7)


def test_every_stage_runs_the_same_commands_as_before_the_shared_flags(tmp_path: Path) -> None:
    # The commands each stage hands to grasp-train and grasp-cv, recorded from the code before the training
    # flags moved to training/args.py: the recipe (and so the bundled model) is the one it was.
    import json
    import shlex

    from export.default_model import Runners, build
    from export.default_model import get_args_parser as recipe_parser

    pinned = json.loads((Path(__file__).parent / "default_model_commands.json").read_text())["runs"]
    work = tmp_path / "WORK"
    commands: list[str] = []

    def train(out: Path, argv: list[str], epochs: int) -> Path:
        commands.append(shlex.join(["grasp-train", *argv, "--epochs", str(epochs), "--out", str(out)]))
        return out / "last.pt"

    def cv(argv: list[str]) -> dict[str, Any]:
        commands.append(shlex.join(["grasp-cv", *argv]))
        return {"results": {}}

    def soup(out: Path, n: int, member: Callable[[Path, int], Path]) -> None:
        for i in range(n):
            member(out / f"seed{i}", i)

    assert set(pinned) == {"defaults", "cv", "soup", "knobs"}
    for name, run in pinned.items():
        commands.clear()
        a = recipe_parser().parse_args(["--work", str(work), "--data", "DATA", *run["argv"]])
        build(a, Runners(train=train, cv=cv, soup=soup))
        assert [c.replace(f"{tmp_path}/", "") for c in commands] == run["commands"], name


def test_the_recipe_options_are_grasp_trains_defaults() -> None:
    # With the shared defaults, the options every stage spells out change nothing: they are the defaults.
    from export.default_model import get_args_parser as recipe_parser
    from export.default_model import recipe_args
    from training.train import get_args_parser as train_parser

    argv = recipe_args(recipe_parser().parse_args([]))
    assert train_parser().parse_args(["--data", "x", *argv]) == train_parser().parse_args(["--data", "x"])


def test_the_staged_mixed_recipe_cross_validates_the_stages_it_trains(tmp_path: Path) -> None:
    # --recipe staged-mixed (the default): the joint CV's folds run the stages the bundled model is trained by,
    # each on its own training side; every command line parses as a grasp-cv or grasp-train run.
    from export.default_model import Runners, build
    from export.default_model import get_args_parser as recipe_parser
    from training.cv import get_args_parser as cv_parser
    from training.train import get_args_parser as train_parser

    trains: dict[str, Any] = {}
    cvs: list[Any] = []

    def train(out: Path, argv: list[str], epochs: int) -> Path:
        trains[out.name] = train_parser().parse_args([*argv, "--epochs", str(epochs), "--out", str(out)])
        return out / "last.pt"

    def cv(argv: list[str]) -> dict[str, Any]:
        cvs.append(cv_parser().parse_args(argv))
        return {"results": {}}

    a = recipe_parser().parse_args(["--work", str(tmp_path), "--data", "DATA", "--cv", "--until", "final"])
    build(a, Runners(train=train, cv=cv))
    (c,) = cvs
    pre, warm, final = trains["pretrain"], trains["warmup"], trains["final"]
    assert c.protocol == "joint" and c.mode == "finetune" and c.models == ["dense+cls"]
    assert c.data == ["crops:DATA/cornell-crops", "cornell:DATA/cornell", "jacquard:DATA/jacquard"]
    # The stages before the fine-tuning, as training.joint_cv.pretrain_fold runs them per fold.
    assert pre.data == ["crops:DATA/cornell-crops"] and pre.epochs == c.joint_pretrain_epochs == 3
    assert warm.data == ["synthetic:600:7", "crops[600]:DATA/cornell-crops"] and c.joint_warmup_synthetic == 600
    assert warm.init == str(tmp_path / "pretrain" / "last.pt") and final.init == str(tmp_path / "warmup" / "last.pt")
    for stage in (pre, warm):
        assert stage.classify and stage.views == 1 and stage.depth_dropout == 0.0 and stage.val_fraction == 0
    assert final.data == ["cornell:DATA/cornell", "jacquard:DATA/jacquard"] and final.mix == [
        "crops:DATA/cornell-crops"
    ]
    assert final.classify and c.joint_mix == final.mix_fraction == 0.5
    for key in ("epochs", "views", "depth_dropout", "depth_mode", "lr", "batch_size", "freeze_blocks", "backbone"):
        assert getattr(c, key) == getattr(final, key), key


def test_print_cv_args_prints_what_the_recipe_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # scripts/joint_finetune_variant.sh runs variants of exactly the joint CV that --cv runs.
    from export.default_model import Runners, build, main
    from export.default_model import get_args_parser as recipe_parser

    ran: list[list[str]] = []

    def cv(argv: list[str]) -> dict[str, Any]:
        ran.append(argv)
        return {"protocol": "joint", "results": {}}

    argv = ["--work", str(tmp_path), "--data", "DATA", "--no-progress"]
    build(recipe_parser().parse_args([*argv, "--cv", "--until", "cv"]), Runners(train=lambda o, a, e: o, cv=cv))
    printed = main(recipe_parser().parse_args([*argv, "--print-cv-args"]))["cv_args"]
    assert capsys.readouterr().out.splitlines() == printed
    assert ran == [[*printed, "--out", str(tmp_path / "cv-joint")]]


def test_a_frozen_encoder_and_a_wider_decoder_reach_every_stage_and_the_cv(tmp_path: Path) -> None:
    # multi-object's recipe: --freeze-backbone --head-channels 128 in each stage, as in its joint CV.
    from export.default_model import Runners, build
    from export.default_model import get_args_parser as recipe_parser
    from training.cv import get_args_parser as cv_parser
    from training.train import get_args_parser as train_parser

    trains: list[Any] = []
    cvs: list[Any] = []

    def train(out: Path, argv: list[str], epochs: int) -> Path:
        trains.append(train_parser().parse_args([*argv, "--epochs", str(epochs), "--out", str(out)]))
        return out / "last.pt"

    def cv(argv: list[str]) -> dict[str, Any]:
        cvs.append(cv_parser().parse_args(argv))
        return {"results": {}}

    flags = ["--freeze-backbone", "--head-channels", "128"]
    a = recipe_parser().parse_args(["--work", str(tmp_path), "--data", "DATA", "--cv", "--until", "final", *flags])
    build(a, Runners(train=train, cv=cv))
    assert len(trains) == 3 and len(cvs) == 1
    for run in (*trains, *cvs):
        assert run.freeze_backbone and run.head_channels == 128
