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


def test_the_multi_object_model_names_every_grasp_of_a_whole_frame(cornell_root: Path) -> None:
    # A real Cornell frame sent whole (roi=full) over HTTP to a real server on the bundled multi-object model.
    import httpx

    from service.runtime import OnnxRuntime
    from testsupport.service_harness import ServerThread, server_settings

    settings = server_settings(model=Path("multi-object"), max_batch_delay_ms=2)
    rgb = next(cornell_root.rglob("pcd0100r.png")).read_bytes()
    with ServerThread(settings, OnnxRuntime(settings.model, settings)) as srv:
        r = httpx.post(
            f"{srv.http_url}/v1/grasp", files={"rgb": ("rgb.png", rgb)}, data={"roi": "full", "top_k": "5"}, timeout=30
        )
    assert r.status_code == 200, r.text
    body = r.json()
    labels = set(OnnxRuntime(settings.model, settings).card.categories)
    assert 1 <= len(body["grasps"]) <= 5
    for g in body["grasps"]:
        assert g["category"]["label"] in labels and 0.0 < g["category"]["score"] <= 1.0
    assert body["categories"] and body["categories"][0]["label"] in labels
