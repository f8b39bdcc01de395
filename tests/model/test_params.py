from __future__ import annotations

from vectornet.model import ModelConfig, VectorNet, count_parameters
from vectornet.model.params import parameter_breakdown


def test_default_count_excludes_decoders() -> None:
    model = VectorNet()
    # 24·64+64 + 2·(128·64+64) + 3·128 (subgraph) + 3·(66·64+64) (Q, K, V), see vectornet.model.params.
    assert parameter_breakdown(model) == {"subgraph": 18_496, "global_graph": 12_864}
    assert count_parameters(model) == 31_360
    decoders = sum(p.numel() for n, p in model.named_parameters() if n.startswith(("decoder.", "node_head.")))
    assert decoders > 0
    assert count_parameters(model, exclude_decoder=False) == 31_360 + decoders


def test_count_scales_with_architecture() -> None:
    deeper = VectorNet(ModelConfig(global_layers=2, node_completion=False))
    assert count_parameters(deeper) == 31_360 + 3 * (64 * 64 + 64)
    frozen = VectorNet()
    for p in frozen.subgraph.parameters():
        p.requires_grad_(False)
    assert count_parameters(frozen) == 12_864
