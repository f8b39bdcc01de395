"""Polyline subgraph network (paper §3.2), run on the ragged flat batch.

Each layer is ``v_i <- [g_enc(v_i); maxpool_j g_enc(v_j)]`` over the vectors ``j`` of ``v_i``'s polyline, where
``g_enc`` = Linear -> LayerNorm -> ReLU with weights shared over nodes and different per layer; the polyline
feature is the max-pool of the last layer's node features.

Two exact identities keep this cheap, with the parameters laid out exactly as the paper's layers:

* The next layer's Linear acts on ``[h_i; g_{p(i)}]`` (node feature, pooled feature of its polyline), so
  ``W [h_i; g_{p(i)}] + b = W_h h_i + (W_g g + b)_{p(i)}``: the pooled half is projected once per *polyline* and
  gathered, instead of materialising the ``[V, 2H]`` concatenation and multiplying it per *vector*.
* The max-pool of ``[h_i; g_{p(i)}]`` over a polyline is ``[g; g]`` (the second half is constant within a
  polyline and the first half pools to ``g``). The polyline feature is therefore ``[g; g]``, which carries no more
  information than ``g``: we return ``g`` (``hidden`` wide). L2-normalising ``[g; g]`` gives ``[ĝ; ĝ] / √2`` and any
  linear map of it is a linear map of ``ĝ``, so the global graph sees the same function class at half the width.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class _MaxPool(torch.autograd.Function):
    """Scatter max-pool whose backward routes each polyline's gradient to the nodes that attain its max.

    PyTorch's own ``amax`` backward splits the gradient evenly among ties, which costs a gather, an equality, a
    tie count (scatter_add) and a division over all ``[V, D]`` nodes, most of a training step here. Ties only
    happen at 0 after the ReLU (where the ReLU's backward zeroes them anyway) or with probability ~0 otherwise, so
    giving every attaining node the full gradient is the same gradient at a fraction of the cost.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: torch.autograd.function.FunctionCtx, nodes: torch.Tensor, vector_polyline: torch.Tensor, size: int
    ) -> torch.Tensor:
        index = vector_polyline.unsqueeze(1).expand_as(nodes)
        out = nodes.new_zeros(size, nodes.shape[1]).scatter_reduce_(0, index, nodes, "amax", include_self=False)
        ctx.save_for_backward(nodes, vector_polyline, out)
        return out

    @staticmethod
    def backward(  # type: ignore[override]
        ctx: torch.autograd.function.FunctionCtx, grad: torch.Tensor
    ) -> tuple[torch.Tensor, None, None]:
        nodes, vector_polyline, out = ctx.saved_tensors  # type: ignore[attr-defined]
        # The comparison is written as floats into the gathered maxima: multiplying by a bool mask instead
        # promotes it element by element, a slow path on CPU.
        attains = out.index_select(0, vector_polyline)
        torch.eq(nodes, attains, out=attains)
        return grad.index_select(0, vector_polyline).mul_(attains), None, None


def max_pool(node_features: torch.Tensor, vector_polyline: torch.Tensor, num_polylines: int) -> torch.Tensor:
    """Max-pool ``[V, D]`` node features into ``[num_polylines, D]`` with one scatter (no padding, no loop).

    Only a polyline's own vectors take part (``include_self=False``), so no value leaks across polylines; a
    polyline without vectors pools to zeros.
    """
    out: torch.Tensor = _MaxPool.apply(node_features, vector_polyline, num_polylines)  # type: ignore[no-untyped-call]
    return out


class SubgraphLayer(nn.Module):
    """One layer: ``g_enc`` (Linear -> LayerNorm -> ReLU) on ``[h_i; g_{p(i)}]``, then the polyline max-pool.

    Args:
        in_features: width of the node features ``h`` (the first layer's input, else ``hidden``).
        hidden: output width; layers after the first also take the ``hidden``-wide pooled feature.
        first: whether this is the first layer (input = raw vectors, no pooled half).
    """

    def __init__(self, in_features: int, hidden: int, first: bool) -> None:
        super().__init__()
        self.node_width = in_features
        self.linear = nn.Linear(in_features if first else in_features + hidden, hidden)
        self.norm = nn.LayerNorm(hidden)

    def forward(
        self, h: torch.Tensor, pooled: torch.Tensor | None, vector_polyline: torch.Tensor, num_polylines: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(node features [V, hidden], pooled features [num_polylines, hidden])`` of this layer."""
        weight, bias = self.linear.weight, self.linear.bias
        if pooled is None:
            z = self.linear(h)
        else:
            per_polyline = torch.addmm(bias, pooled, weight[:, self.node_width :].t())
            # A plain GEMM then an in-place add of the gathered polyline half: addmm with the gathered tensor as
            # its input would first copy it into the output, one more pass over [V, hidden].
            z = torch.mm(h, weight[:, : self.node_width].t()).add_(per_polyline.index_select(0, vector_polyline))
        # In-place ReLU is safe: layer_norm saves its input and statistics for backward, not its output.
        out = F.layer_norm(z, self.norm.normalized_shape, self.norm.weight, self.norm.bias, self.norm.eps).relu_()
        return out, max_pool(out, vector_polyline, num_polylines)


class PolylineSubgraph(nn.Module):
    """``num_layers`` subgraph layers followed by the polyline max-pool.

    Args:
        in_features: width of the input vector features.
        hidden: width of every ``g_enc`` (the paper's 64).
        num_layers: ``L_p`` (the paper's 3).
    """

    def __init__(self, in_features: int, hidden: int = 64, num_layers: int = 3) -> None:
        super().__init__()
        if num_layers < 1:
            raise ValueError(f"subgraph needs at least one layer, got {num_layers}")
        self.hidden = hidden
        self.layers = nn.ModuleList(
            SubgraphLayer(in_features if i == 0 else hidden, hidden, first=i == 0) for i in range(num_layers)
        )

    def forward(self, vectors: torch.Tensor, vector_polyline: torch.Tensor, num_polylines: int) -> torch.Tensor:
        """Encode ``[V, in_features]`` vectors into ``[num_polylines, hidden]`` polyline features."""
        h, pooled = self.layers[0](vectors, None, vector_polyline, num_polylines)
        for layer in self.layers[1:]:
            h, pooled = layer(h, pooled, vector_polyline, num_polylines)
        polylines: torch.Tensor = pooled
        return polylines
