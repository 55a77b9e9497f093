"""The bundled models: ``--model NAME`` / ``GRASP_MODEL=NAME`` picks one by name; each loads and answers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from service.settings import BUNDLED_MODELS, DEFAULT_MODEL, Settings, bundled_model_names


def test_a_bare_name_is_a_bundled_model_and_a_path_stays_a_path(tmp_path: Path) -> None:
    names = bundled_model_names()
    assert names[0] == "default" and "multi-object" in names
    assert Settings(model=Path("default")).model == DEFAULT_MODEL
    assert Settings(model=Path("multi-object")).model == BUNDLED_MODELS / "multi-object.onnx"
    assert Settings(model=tmp_path / "mine.onnx").model == tmp_path / "mine.onnx"
    with pytest.raises(ValidationError, match="no bundled model named 'multiobject'; bundled: default, "):
        Settings(model=Path("multiobject"))


@pytest.mark.parametrize("name", ["default", "multi-object"])
def test_every_bundled_model_loads_and_answers(name: str) -> None:
    from service.runtime import OnnxRuntime

    runtime = OnnxRuntime(Settings(model=Path(name)).model, Settings(intra_op_threads=1))
    card = runtime.card
    size = card.spec().input_size
    x = np.zeros((1, 3, size, size), np.float32)
    out = runtime.predict_alone(x)
    assert card.regions and set(out) >= {card.onnx.grasp_output}
    if name == "multi-object":
        # 15 categories and a class map: every grasp of a frame gets its own object's category.
        assert len(card.categories) == 15 and card.onnx.class_map_output in out
        assert out[card.onnx.class_map_output].shape[1] == 15
