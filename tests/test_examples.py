from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest
import torch

from vectornet.data.sample import collate
from vectornet.data.synthetic import generate_scenario
from vectornet.model import ModelConfig, VectorNet
from vectornet.vectorize.config import VectorizeConfig
from vectornet.vectorize.vectorize import vectorize_scenario

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def diagnose() -> ModuleType:
    return _load("diagnose_model")


def test_attention_summary_recognises_uniform_and_sharp_attention(diagnose: ModuleType) -> None:
    batch = collate(vectorize_scenario(generate_scenario(0, 0), VectorizeConfig(targets="all")))
    torch.manual_seed(0)
    model = VectorNet(ModelConfig(hidden=16, global_width=16, decoder_hidden=16)).eval()
    query = model.global_graph.layers[0].query
    with torch.no_grad():
        query.weight.zero_()
        query.bias.zero_()
    uniform = diagnose.attention_summary(model, batch)
    counts = torch.bincount(batch.polyline_scene).double()
    assert uniform["entropy_of_uniform"] == pytest.approx(1.0, abs=1e-5)
    assert uniform["largest_weight"] == pytest.approx(float((1.0 / counts).mean()), abs=1e-6)
    assert 0.0 < uniform["map_share"] < 1.0
    with torch.no_grad():
        query.weight.normal_(0.0, 50.0)
    sharp = diagnose.attention_summary(model, batch)
    assert sharp["entropy_of_uniform"] < 0.5 and sharp["largest_weight"] > uniform["largest_weight"]


def test_endpoint_coverage_is_the_distance_to_the_nearest_map_point(diagnose: ModuleType) -> None:
    batch = collate(vectorize_scenario(generate_scenario(1, 0), VectorizeConfig(targets="all")))
    coverage = diagnose.endpoint_coverage(batch)
    assert coverage.shape == (batch.num_scenes,) and bool((coverage >= 0).all())
    far = collate(vectorize_scenario(generate_scenario(1, 0), VectorizeConfig(targets="all")))
    far.future[:] += 1e4  # every endpoint far from every map point
    assert bool((diagnose.endpoint_coverage(far) > 9e3).all())


def test_longitudinal_lateral_split(diagnose: ModuleType) -> None:
    future = torch.zeros(2, 3, 2)
    future[0, :, 0] = torch.tensor([1.0, 2.0, 3.0])  # heading +x
    future[1, :, 1] = torch.tensor([1.0, 2.0, 3.0])  # heading +y
    error = torch.tensor([[2.0, -1.0], [2.0, -1.0]])
    along, across = diagnose.longitudinal_lateral(error, future)
    torch.testing.assert_close(along, torch.tensor([2.0, -1.0]))
    torch.testing.assert_close(across.abs(), torch.tensor([1.0, 2.0]))
