"""``grasp-cv --protocol joint``: one training per fold serves the crops CV and the Cornell RGB-D CV at once.

Every ``--data`` set is tested on its own object-wise folds: ``cornell-crops`` on blocks of consecutive
object ids (:func:`training.data.splits.object_blocks`), any other set on random object-wise folds
(``--split``'s first object-wise choice, ``object`` by default). Fold ``k`` trains on every tested set's
folds other than ``k`` plus all of ``--extra`` (Jacquard, synthetic), and tests each set's fold ``k``:
RGB-D sets with their depth and again without it (an RGB-only camera), RGB-only sets as they are.

Per test set and condition the report gives, mean and per fold, each with its bootstrap 95 % interval
over objects (:mod:`training.intervals`): grasp accuracy (top grasp, rectangle metric), category
accuracy (the top label, :func:`training.evaluation.top_category`) and the "always the training side's
most common category" baseline. Labels are positions in :data:`training.data.categories.CATEGORIES`.
``--variants N`` records how many variants the reported recipe was chosen from.

Modes as in :mod:`training.cv`: ``cached`` freezes the pretrained encoder and trains only the head on
cached features (the dense head included, through :mod:`training.pyramid_cache`); ``finetune`` trains
every fold with :func:`training.loop.fit`. With ``--joint-mix F`` (finetune) the RGB-only sets' training
folds are not pooled with the rest: every batch draws the fraction ``F`` of its views from them
(:mod:`training.mixing`, the recipe of the bundled model), and an epoch is one pass over the RGB-D side.
With ``--joint-pretrain-epochs E`` every fold is trained in stages, as ``make default-model --recipe staged``
trains the bundled model but on the fold's own training side only: E epochs on its RGB-only folds (one view
each, with categories), optionally a depth warm-up (``--joint-warmup-synthetic N`` synthetic RGB-D scenes
beside ``--joint-warmup-crops`` of those RGB-only images, one epoch), then the fine-tuning above from those
weights (the class map carried over).
A dense model's category is read two ways (:mod:`training.evaluation`): at the top grasp's centre
(``class_accuracy``) and pooled over the grasp region (``pooled_class_accuracy``).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from training.cv_cached import fit_head_on_cache
from training.cv_config import CVConfig, ModelKind
from training.cv_fold import evaluate_fold, fit_fold
from training.cv_report import fold_result, object_key, summarize
from training.data.categories import CATEGORIES
from training.data.records import RGB_ONLY_SOURCES, GraspRecord
from training.data.splits import kfold
from training.evaluation import evaluate
from training.features import FeatureCache, cache_features, feature_batches
from training.intervals import format_ci, majority_baseline, score
from training.loop import fit
from training.models import build_head, build_model, completed_epochs, load_checkpoint
from training.optim import freeze, set_threads
from training.pyramid_cache import FlatPyramid, PyramidHead
from training.views import GraspViews, load_samples

#: how each source's test folds are made (any other source: random object-wise folds)
SPLIT_OF_SOURCE = {"cornell-crops": "blocks"}


@dataclass
class JointConfig:
    """A joint cross-validation: the shared CV options plus what only the joint protocol has."""

    cv: CVConfig = field(default_factory=CVConfig)
    variants: int = 1  # how many variants the reported recipe was chosen from
    note: str = ""
    crops_views: int = 2  # cached mode: augmented views per RGB-only (crops) training image
    mix_fraction: float = 0.0  # finetune: share of every batch from the RGB-only sets (0: pooled with the rest)
    pretrain_epochs: int = 0  # finetune: per-fold pretraining on the RGB-only training folds first (0: none)
    warmup_synthetic: int = 0  # ...then a depth warm-up on this many synthetic RGB-D scenes (0: none)
    warmup_crops: int = 600  # beside this many of the fold's RGB-only training images
    synthetic_seed: int = 7

    def __post_init__(self) -> None:
        if not 0.0 <= self.mix_fraction < 1.0:
            raise ValueError(f"--joint-mix is a fraction of a batch in [0, 1), got {self.mix_fraction}")
        if self.pretrain_epochs < 0 or self.warmup_synthetic < 0 or self.warmup_crops < 0:
            raise ValueError("--joint-pretrain-epochs, --joint-warmup-synthetic and --joint-warmup-crops count: >= 0")
        if self.variants < 1:
            raise ValueError(f"variants counts the recipes tried: at least 1, got {self.variants}")
        if len(self.cv.kinds) != 1:
            raise ValueError(f"the joint protocol trains one model kind per run, got {self.cv.kinds}")


@dataclass
class TestSet:
    """One tested dataset: its records, how its folds are made, and the conditions it is tested under."""

    name: str
    records: list[GraspRecord]
    split: str
    folds: list[tuple[list[int], list[int]]]

    @property
    def rgb_only(self) -> bool:
        return all(r.source in RGB_ONLY_SOURCES for r in self.records)

    @property
    def conditions(self) -> tuple[str, ...]:
        return ("rgb",) if self.rgb_only else ("rgbd", "rgb")


def make_test_sets(cfg: CVConfig, specs: Sequence[str]) -> list[TestSet]:
    from training.data.sources import parse_source

    sets = []
    for spec in specs:
        recs = parse_source(spec)
        sources = {r.source for r in recs}
        split = SPLIT_OF_SOURCE.get(sources.pop(), "object") if len(sources) == 1 else "object"
        sets.append(TestSet(spec.partition(":")[0] or spec, recs, split, kfold(recs, cfg.folds, split, cfg.train.seed)))
    names = [s.name for s in sets]
    if len(set(names)) != len(names):
        raise ValueError(f"each --data set must be of a different kind in the joint protocol, got {names}")
    return sets


def _fold_entry(
    f: int, n_train: int, ev: dict[str, Any], recs: Sequence[GraspRecord], train_labels: list[str | None]
) -> dict[str, Any]:
    objects = [object_key(r) for r in recs]
    entry = fold_result(f, n_train, ev, 0.0, [r.image_id for r in recs], objects)
    pooled = list(ev.get("pooled_class_correct", []))
    if any(p is not None for p in pooled):
        entry["pooled_class_correct_per_image"] = pooled
        s = score(pooled, objects)
        entry["pooled_class_accuracy"], entry["pooled_class_accuracy_ci95"] = s["mean"], s["ci95"]
    base = majority_baseline(train_labels, [r.category for r in recs])
    entry["majority_correct_per_image"] = base
    s = score(base, entry["test_objects"])
    entry["majority_class_accuracy"], entry["majority_class_accuracy_ci95"] = s["mean"], s["ci95"]
    return entry


def summarize_joint(folds: list[dict[str, Any]]) -> dict[str, Any]:
    """:func:`training.cv_report.summarize` plus the majority baseline over all folds, with its interval."""
    out = summarize(folds)
    objs = [o for f in folds for o in f["test_objects"]]
    s = score([c for f in folds for c in f["majority_correct_per_image"]], objs)
    out["majority_class_accuracy"], out["majority_class_accuracy_ci95"] = s["mean"], s["ci95"]
    if all("pooled_class_correct_per_image" in f for f in folds):
        s = score([c for f in folds for c in f["pooled_class_correct_per_image"]], objs)
        out["pooled_class_accuracy"], out["pooled_class_accuracy_ci95"] = s["mean"], s["ci95"]
    out["class_fold_accuracies"] = [f["class_accuracy"] for f in folds]
    out["objects"] = len(set(objs))
    return out


def _train_labels(sets: Sequence[TestSet], f: int, extra: Sequence[GraspRecord]) -> list[str | None]:
    return [s.records[i].category for s in sets for i in s.folds[f][0]] + [r.category for r in extra]


def run_cached_joint(
    jcfg: JointConfig, sets: Sequence[TestSet], extra: Sequence[GraspRecord], kind: ModelKind
) -> dict[str, Any]:
    cfg = jcfg.cv
    categories = list(CATEGORIES) if kind.classify else []
    mcfg = cfg.model_config(kind, len(CATEGORIES))
    spec = mcfg.preprocess_spec()
    encoder: torch.nn.Module = build_model(mcfg).backbone
    freeze(encoder)
    if kind.head == "dense":
        encoder = FlatPyramid(encoder)
    aug = cfg.train_config(Path(cfg.out)).augment
    t0 = time.perf_counter()
    train_c: dict[str, FeatureCache] = {}
    test_c: dict[tuple[str, str], FeatureCache] = {}
    for s in sets:
        samples = load_samples(s.records, cfg.train.progress)
        views = jcfg.crops_views if s.rgb_only else cfg.train.views
        train_c[s.name] = cache_features(
            encoder,
            GraspViews(samples, spec, categories, True, views, cfg.train.seed, aug),
            progress=cfg.train.progress,
        )
        for cond in s.conditions:
            test_c[s.name, cond] = cache_features(
                encoder, GraspViews(samples, spec, categories, False, depth=cond == "rgbd"), progress=cfg.train.progress
            )
    extra_c = None
    if extra:
        views_x = GraspViews(
            load_samples(extra, cfg.train.progress), spec, categories, True, cfg.extra_views, cfg.train.seed + 1
        )
        extra_c = cache_features(encoder, views_x, progress=cfg.train.progress)
    feature_seconds = time.perf_counter() - t0
    print(f"features cached in {feature_seconds:.0f} s", file=sys.stderr)
    shapes = encoder.shapes if isinstance(encoder, FlatPyramid) else []

    per: dict[tuple[str, str], list[dict[str, Any]]] = {(s.name, c): [] for s in sets for c in s.conditions}
    head_seconds = 0.0
    for f in range(cfg.folds):
        t1 = time.perf_counter()
        parts = [train_c[s.name].select(s.folds[f][0]) for s in sets] + ([extra_c] if extra_c is not None else [])
        train = FeatureCache.concat(parts)
        head = train_cached_head(cfg, mcfg, shapes, train, cfg.train.seed + f)
        head_seconds += time.perf_counter() - t1
        labels = _train_labels(sets, f, extra)
        for s in sets:
            te = s.folds[f][1]
            for cond in s.conditions:
                batches = feature_batches(test_c[s.name, cond].select(te), cfg.train.batch_size, False)
                ev = evaluate(head, batches, kind.head, cfg.model.input_size, categories)
                per[s.name, cond].append(_fold_entry(f, len(train), ev, [s.records[i] for i in te], labels))
                print(f"fold {f} {s.name} {cond}: grasp {ev['grasp_accuracy']:.3f}", file=sys.stderr)
    return {"per": per, "feature_seconds": feature_seconds, "head_train_seconds": head_seconds}


def train_cached_head(
    cfg: CVConfig, mcfg: Any, shapes: list[tuple[int, int, int]], train: FeatureCache, seed: int
) -> torch.nn.Module:
    """A head trained on cached features (a dense head on :class:`FlatPyramid` rows when ``shapes`` is given)."""
    torch.manual_seed(seed)
    if shapes:
        head: torch.nn.Module = PyramidHead(build_head(mcfg, 0, 0), shapes)
    else:
        head = build_head(mcfg, int(train.feats.shape[1]), int(train.feats.shape[2]))
    fit_head_on_cache(cfg, mcfg, head, train, seed)
    return head


def pretrain_fold(
    jcfg: JointConfig,
    mcfg: Any,
    out: Path,
    rgb_train: Sequence[GraspRecord],
    categories: Sequence[str],
) -> str:
    """A fold's stages before its fine-tuning (``--joint-pretrain-epochs``, ``--joint-warmup-synthetic``), each
    resumable, on that fold's RGB-only training images only; returns the checkpoint the fine-tuning starts from."""
    from training.data.sources import evenly_spread, parse_source

    base = jcfg.cv.train
    if not rgb_train:
        raise SystemExit("--joint-pretrain-epochs needs an RGB-only --data set (crops) to pretrain on")
    # As make default-model's stages before the fine-tuning: one view at the input size, no depth dropout.
    stage = dataclasses.replace(base, plot=False, validate="last", views=1, mix=[], depth_dropout=0.0, view_size=0)
    pre = out / "pretrain"
    if completed_epochs(pre / "last.pt") < jcfg.pretrain_epochs:
        fit(mcfg, dataclasses.replace(stage, out=str(pre), epochs=jcfg.pretrain_epochs), rgb_train, [], categories)
    init = pre / "last.pt"
    if jcfg.warmup_synthetic:
        warm = out / "warmup"
        if completed_epochs(warm / "last.pt") < 1:
            synthetic = parse_source(f"synthetic:{jcfg.warmup_synthetic}:{jcfg.synthetic_seed}")
            records = synthetic + evenly_spread(list(rgb_train), min(jcfg.warmup_crops, len(rgb_train)))
            fit(mcfg, dataclasses.replace(stage, out=str(warm), epochs=1, init=str(init)), records, [], categories)
        init = warm / "last.pt"
    return str(init)


def run_finetune_joint(
    jcfg: JointConfig, sets: Sequence[TestSet], extra: Sequence[GraspRecord], kind: ModelKind
) -> dict[str, Any]:
    cfg = jcfg.cv
    categories = list(CATEGORIES) if kind.classify else []
    mcfg = cfg.model_config(kind, len(CATEGORIES))
    per: dict[tuple[str, str], list[dict[str, Any]]] = {(s.name, c): [] for s in sets for c in s.conditions}
    mixing = jcfg.mix_fraction > 0
    mixed = [s for s in sets if mixing and s.rgb_only]
    if mixing and (not mixed or len(mixed) == len(sets)):
        raise SystemExit("--joint-mix needs an RGB-only --data set (crops) and an RGB-D one (cornell) to mix")
    tcfg = cfg.train
    if mixing:
        tcfg = dataclasses.replace(tcfg, mix=[s.name for s in mixed], mix_fraction=jcfg.mix_fraction)
    for f in range(cfg.folds):
        out = Path(cfg.out) / kind.name.replace("/", "_") / "joint" / f"fold{f}"
        train_records = [s.records[i] for s in sets if s not in mixed for i in s.folds[f][0]] + list(extra)
        mix_records = [s.records[i] for s in mixed for i in s.folds[f][0]]
        # Validation reads the RGB-D set's fold (never used to choose anything: validate="last").
        val = next(([s.records[i] for i in s.folds[f][1]] for s in sets if not s.rgb_only), [])
        if completed_epochs(out / "last.pt") < cfg.train.epochs:
            fold_cfg = tcfg
            if jcfg.pretrain_epochs:
                rgb_train = [s.records[i] for s in sets if s.rgb_only for i in s.folds[f][0]]
                init = pretrain_fold(jcfg, mcfg, out, rgb_train, categories)
                fold_cfg = dataclasses.replace(tcfg, init=init)
            fit_fold(cfg, mcfg, out, train_records, val, categories, mix_records, fold_cfg)
        model, _ = load_checkpoint(out / "last.pt")
        labels = _train_labels(sets, f, extra)
        for s in sets:
            recs = [s.records[i] for i in s.folds[f][1]]
            samples = load_samples(recs)
            for cond in s.conditions:
                ev = evaluate_fold(model, samples, mcfg, categories, depth=cond == "rgbd")
                per[s.name, cond].append(_fold_entry(f, len(train_records) + len(mix_records), ev, recs, labels))
                print(f"fold {f} {s.name} {cond}: grasp {ev['grasp_accuracy']:.3f}", file=sys.stderr)
    return {"per": per}


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True)
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def run_joint(jcfg: JointConfig, command: str = "") -> dict[str, Any]:
    """Run the joint CV; write ``cv.json`` and ``cv.md`` into ``--out``; returns the report."""
    from training.data.sources import parse_sources

    cfg = jcfg.cv
    commit = git_commit()  # at the start: the code that runs, even if the checkout moves on during the run
    set_threads(cfg.train.threads)
    t0 = time.perf_counter()
    sets = make_test_sets(cfg, cfg.data)
    extra = parse_sources(cfg.extra) if cfg.extra else []
    kind = ModelKind.parse(cfg.kinds[0], cfg.model.backbone)
    run = run_cached_joint if cfg.mode == "cached" else run_finetune_joint
    body = run(jcfg, sets, extra, kind)
    per = body.pop("per")
    results = {
        name: {
            "split": next(s.split for s in sets if s.name == name),
            **{cond: summarize_joint(folds) for (n, cond), folds in per.items() if n == name},
        }
        for name in [s.name for s in sets]
    }
    report = {
        "command": command,
        "note": jcfg.note or f"joint object-wise CV of {kind.name} ({cfg.mode}) on {', '.join(cfg.data)}",
        "date": datetime.date.today().isoformat(),
        "commit": commit,
        "protocol": "joint",
        "variants": jcfg.variants,
        "mix_fraction": jcfg.mix_fraction,
        "stages": {
            "pretrain_epochs": jcfg.pretrain_epochs,
            "warmup_synthetic": jcfg.warmup_synthetic,
            "warmup_crops": jcfg.warmup_crops,
            "synthetic_seed": jcfg.synthetic_seed,
        },
        "model": kind.name,
        "mode": cfg.mode,
        "categories": list(CATEGORIES),
        "config": dataclasses.asdict(cfg),
        "extra_train_images": len(extra),
        "torch_threads": torch.get_num_threads(),
        "results": results,
        **body,
        "wall_seconds": time.perf_counter() - t0,
    }
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "cv.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "cv.md").write_text(joint_table(report))
    return report


CONDITION_TITLES = {"rgbd": "RGB-D", "rgb": "RGB only"}


def joint_table(report: dict[str, Any]) -> str:
    """One row per test set and condition: accuracies with their 95 % intervals over objects."""
    lines = [
        f"{report['model']} ({report['mode']}), chosen from {report['variants']} variant(s); "
        "95 % intervals: bootstrap over objects",
        "",
        "| Test set | Split | Images | Objects | Grasp accuracy | Category (top grasp) | Category (pooled)"
        " | Most common category |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, res in report["results"].items():
        for cond, title in CONDITION_TITLES.items():
            r = res.get(cond)
            if r is None:
                continue
            lines.append(
                f"| {name} ({title}) | {res['split']} | {r['images']} | {r['objects']}"
                f" | {format_ci(r['grasp_accuracy'], r.get('grasp_accuracy_ci95'))}"
                f" | {format_ci(r['class_accuracy'], r.get('class_accuracy_ci95'))}"
                f" | {format_ci(r.get('pooled_class_accuracy'), r.get('pooled_class_accuracy_ci95'))}"
                f" | {format_ci(r['majority_class_accuracy'], r.get('majority_class_accuracy_ci95'))} |"
            )
    return "\n".join(lines) + "\n"


def main(cfg: CVConfig, args: argparse.Namespace, command: str) -> dict[str, Any]:
    """``grasp-cv --protocol joint`` (``cfg`` from the shared CV options, the rest from ``args``)."""
    jcfg = JointConfig(
        cv=cfg,
        variants=args.variants,
        note=args.note,
        crops_views=args.crops_views,
        mix_fraction=args.joint_mix,
        pretrain_epochs=args.joint_pretrain_epochs,
        warmup_synthetic=args.joint_warmup_synthetic,
        warmup_crops=args.joint_warmup_crops,
    )
    report = run_joint(jcfg, command)
    print(joint_table(report), end="")
    print(f"wall time {report['wall_seconds']:.0f} s; written to {Path(cfg.out) / 'cv.json'}")
    return report
