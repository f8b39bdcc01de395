"""Parameter counts, reported the way the paper's Table 4 does (prediction decoders excluded).

The paper reports 72K parameters for its 64-unit model (3 subgraph layers, 1 global layer). With the default
:class:`~vectornet.model.vectornet.ModelConfig` (24 input features) our count, decoders excluded, is **31,360**:

* subgraph: ``24·64+64`` (layer 1) ``+ 2·(128·64+64)`` (layers 2-3) ``+ 3·128`` (LayerNorms) = 18,496;
* global graph: Q, K and V, each ``(64+2)·64+64`` = 12,864 (64-d polyline feature plus the 2-d identifier).

Why it differs: the paper does not publish enough detail to reproduce 72K (its input width, whether ``φ_rel``'s
concatenation doubles the polyline feature, and what else it counts are unstated). Two of our choices are
deliberate and leave the function class unchanged: the polyline feature is the 64-d pooled ``g`` instead of the
paper's ``[g; g]`` (see :mod:`vectornet.model.subgraph`), which would add 3·64·64 = 12,288 parameters (43,648 in
all), and the identifier embedding is the raw scaled coordinates (no learned embedding). Neither the trajectory
decoder nor the node-completion head ``φ_node`` is counted (the paper counts the same 72K with and without the
auxiliary task, so ``φ_node`` is not in it).
"""

from __future__ import annotations

from typing import Final

from torch import nn

_DECODER_PREFIXES: Final = ("decoder.", "node_head.")


def count_parameters(model: nn.Module, exclude_decoder: bool = True) -> int:
    """Number of trainable parameters; by default without the trajectory decoder and ``φ_node``."""
    return sum(count for count in parameter_breakdown(model, exclude_decoder).values())


def parameter_breakdown(model: nn.Module, exclude_decoder: bool = True) -> dict[str, int]:
    """Trainable parameters per top-level submodule (e.g. ``subgraph``, ``global_graph``)."""
    counts: dict[str, int] = {}
    for name, parameter in model.named_parameters():
        if not parameter.requires_grad or (exclude_decoder and name.startswith(_DECODER_PREFIXES)):
            continue
        top = name.split(".", 1)[0]
        counts[top] = counts.get(top, 0) + parameter.numel()
    return counts
