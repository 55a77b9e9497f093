"""The offline tools name the bundled models as ``grasp-serve --model`` does."""

from __future__ import annotations

from pathlib import Path

import pytest

from export.eval import resolve_model
from service.runtime import ModelLoadError
from service.settings import BUNDLED_MODELS, DEFAULT_MODEL, bundled_model_names


def test_bundled_names_and_paths() -> None:
    assert resolve_model(None) == DEFAULT_MODEL
    for name in bundled_model_names():
        assert resolve_model(name) == BUNDLED_MODELS / f"{name}.onnx"
    assert resolve_model("runs/x/fp32.onnx") == Path("runs/x/fp32.onnx")


def test_an_unknown_name_lists_the_bundled_ones() -> None:
    with pytest.raises(ModelLoadError, match="no bundled model named 'nope'; bundled: default"):
        resolve_model("nope")
