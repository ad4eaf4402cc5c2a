"""The default-model recipe end to end at toy size (the real run is `a4d-edge recipe default`)."""

import json

import pytest

pytest.importorskip("torch")
pytest.importorskip("pybullet")


@pytest.mark.slow
def test_recipe_builds_a_verified_model_with_a_card(tmp_path):
    from a4d_edge.recipe import RecipeOptions, build_default
    from a4d_edge.runtime.engine import InferenceEngine

    out = tmp_path / "model"
    res = build_default(RecipeOptions(out=str(out), work=str(tmp_path / "work"), objects=24, views=1, epochs=1,
                                      scene_views=1, eval_scenes=2,
                                      arch="a4d-tiny", batch_size=8))
    for f in ("model.onnx", "bundle.a4db", "demo_key.pub", "demo_key.DEMO-ONLY.pem", "MODEL_CARD.md",
              "reliability.png", "export_report.json", "recipe_report.json"):
        assert (out / f).is_file(), f
    assert res["export"]["parity"]["fp32"]["decision_flips"] == 0
    eng = InferenceEngine(out / "model.onnx")
    assert eng.info.fingerprint == json.loads((out / "export_report.json").read_text())["encoder_fingerprint"]
    card = (out / "MODEL_CARD.md").read_text()
    assert "Synthetic" in card and "a4d-edge recipe default" in card and "A: seen classes" in card
    assert "test_A" in res["trained"]
