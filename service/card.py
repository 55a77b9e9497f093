"""The model card: ``MODEL.json`` beside ``MODEL.onnx``, everything the service needs to run a model without torch.

Written by ``grasp-export`` and read by the service's runtime and ``grasp-eval``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from service.preprocess import PreprocessSpec
from service.readout import DENSE_MIN_QUALITY, DENSE_NMS_RADIUS, DENSE_REGION_NMS_RADIUS, DENSE_SUBPIXEL, HEADS

CARD_FORMAT = "grasp-model-card/1"


class CardError(ValueError):
    """A model card is missing, unreadable or inconsistent."""


class OnnxInfo(BaseModel):
    model_config = ConfigDict(extra="allow")

    file: str = Field(description="ONNX file name, relative to the card")
    input: str = "input"
    grasp_output: str = "grasp"
    class_output: str | None = None
    #: dense models: per-pixel category logits (N, C, H/4, W/4) at the grasp maps' resolution, read where each grasp is
    class_map_output: str | None = None
    opset: int = 17
    precision: Literal["fp32", "int8"] = "fp32"
    sha256: str | None = None


class DenseDecoding(BaseModel):
    """How the service decodes a ``dense`` head's maps into grasps (:func:`service.readout.dense_peaks`)."""

    # A misspelt key would otherwise be dropped silently and the defaults used.
    model_config = ConfigDict(extra="forbid")

    nms_radius: int = Field(default=DENSE_NMS_RADIUS, ge=0, description="peak neighbourhood and NMS radius, map px")
    #: Over a region or a whole frame ``top_k`` should span the objects in it, not five peaks on the best one:
    #: 4 found 92.1 % of the objects of the two-object development frames in the top 5, against 86.2 % at 2
    #: (docs/accuracy.md, "Ranking across objects"); the default crop keeps ``nms_radius``.
    region_nms_radius: int = Field(
        default=DENSE_REGION_NMS_RADIUS, ge=0, description="peak neighbourhood and NMS radius over a region, map px"
    )
    min_quality: float = Field(default=DENSE_MIN_QUALITY, ge=0.0, le=1.0, description="weakest peak kept")
    subpixel: bool = Field(default=DENSE_SUBPIXEL, description="refine each peak's centre within its map pixel")
    #: where a grasp's category is read from the class map (service.region_readout.grasp_categories)
    category_readout: Literal["centre", "rectangle"] = Field(
        default="centre", description="a grasp's category: the class map at its centre, or pooled over its rectangle"
    )


class ModelCard(BaseModel):
    model_config = ConfigDict(extra="allow")

    format: str = CARD_FORMAT
    name: str
    version: str
    description: str = ""
    backbone: str
    head: str
    #: multigrasp: the S of the S x S cells; dense (optional): the side M of the square maps
    grid: int | None = None
    #: "optional": the model also serves RGB alone (its depth channel then empty); "required": depth must be sent
    depth: Literal["required", "optional"] = "required"
    dense: DenseDecoding | None = None
    categories: list[str] = Field(default_factory=list)
    #: True when the ONNX input has dynamic height and width (a fully convolutional dense model): the model can see a
    #: region of interest or the whole frame (``roi``); False: only the default centred crop, and ``roi`` is a 422
    regions: bool = False
    preprocess: dict[str, Any]
    onnx: OnnxInfo
    training: dict[str, Any] = Field(default_factory=dict)
    evaluation: dict[str, Any] = Field(default_factory=dict)
    parity: dict[str, Any] = Field(default_factory=dict)
    created: str | None = None

    def spec(self) -> PreprocessSpec:
        return PreprocessSpec.from_dict(self.preprocess)

    def decode_options(self) -> dict[str, Any]:
        """Keyword arguments of :func:`service.readout.decode_grasps` for this card's head."""
        if self.head != "dense":
            return {}
        return (self.dense or DenseDecoding()).model_dump(exclude={"category_readout", "region_nms_radius"})

    def check(self) -> ModelCard:
        if self.head not in HEADS:
            raise CardError(f"card head {self.head!r} is not one of {HEADS}")
        if self.head == "multigrasp" and not self.grid:
            raise CardError("a multigrasp card needs a grid size")
        if self.grid is not None and self.grid < 1:
            raise CardError(f"card grid must be a positive size, got {self.grid}")
        if self.dense is not None and self.head != "dense":
            raise CardError(f"card has a 'dense' entry but its head is {self.head!r}")
        if bool(self.categories) != bool(self.onnx.class_output or self.onnx.class_map_output):
            raise CardError("categories and onnx.class_output (or onnx.class_map_output) must be given together")
        if self.onnx.class_map_output and self.head != "dense":
            raise CardError(f"onnx.class_map_output needs a dense head, not {self.head!r}")
        if self.regions and self.head != "dense":
            raise CardError(f'"regions": true needs a fully convolutional dense head, not {self.head!r}')
        try:
            self.spec()
        except (KeyError, TypeError, ValueError) as exc:
            raise CardError(f"card preprocess entry is invalid: {exc}") from None
        return self


def card_path_for(onnx_path: str | Path) -> Path:
    """``MODEL.onnx`` -> ``MODEL.json``."""
    return Path(onnx_path).with_suffix(".json")


def load_card(path: str | Path) -> ModelCard:
    """Read and validate a card (``.json``, or the ``.onnx`` it sits beside)."""
    p = Path(path)
    if p.suffix == ".onnx":
        p = card_path_for(p)
    try:
        raw = json.loads(p.read_text())
    except FileNotFoundError:
        raise CardError(f"model card not found: {p}") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise CardError(f"model card {p} is unreadable: {exc}") from None
    try:
        return ModelCard.model_validate(raw).check()
    except ValidationError as exc:
        raise CardError(f"model card {p} is invalid: {exc}") from None


def save_card(card: ModelCard, path: str | Path) -> Path:
    """Write a card atomically (write to a temporary file, then rename)."""
    p = Path(path)
    tmp = p.with_suffix(p.suffix + ".tmp")
    tmp.write_text(json.dumps(card.model_dump(mode="json"), indent=2, sort_keys=False) + "\n")
    tmp.replace(p)
    return p
