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

Training also computes each layer's weight gradient ``∂z^T h`` itself (:func:`weight_grad`): for this shape (a
reduction over every vector into a ``hidden × width`` matrix) one GEMM does not keep two threads busy, and a
batched GEMM over one slice of the vectors per thread does (``benchmarks/results/split_batch.md``).

On the CPU in float32, each layer runs on the native kernels of :mod:`vectornet.kernels`: the forward (GEMM,
LayerNorm, ReLU, max-pool) in one pass over the nodes, the backward of the LayerNorm, ReLU and max-pool in
another, instead of about a dozen torch ops; the last layer does not write its node features, which nothing
reads. Without autograd the whole subgraph is one kernel call, which a ``torch.compile`` inference graph also
makes, as the op ``vectornet::native_subgraph``. Elsewhere (a GPU, bfloat16 autocast, export, a compiled graph
with autograd) or without a C compiler the same layers run as torch ops, to float32 rounding the same numbers.
"""

from __future__ import annotations

from typing import Final, cast

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils import flop_counter
from torch.utils._python_dispatch import _get_current_dispatch_mode

from vectornet import kernels

# torch's FLOP counter (the benchmarks' FLOP figures) knows addmm but not its in-place form, which the layers use.
if torch.ops.aten.addmm_ not in flop_counter.flop_registry:
    _count_addmm = flop_counter.flop_registry[torch.ops.aten.addmm]
    flop_counter.register_flop_formula(torch.ops.aten.addmm_, get_raw=True)(_count_addmm)

# Below this many vectors the weight gradient is one GEMM: per-thread slices would be too small to pay.
_SPLIT_MIN_ROWS: Final = 4096


def _scatter_max(nodes: torch.Tensor, index: torch.Tensor, num_polylines: int) -> torch.Tensor:
    """``[num_polylines, D]`` per-polyline maxima of ``[V, D]`` nodes; ``index`` is ``[V, D]``, a polyline per row.

    Only a polyline's own vectors take part (``include_self=False``, also the faster CPU kernel here), so no
    value leaks across polylines; a polyline without vectors pools to zeros.
    """
    return nodes.new_zeros(num_polylines, nodes.shape[1]).scatter_reduce_(0, index, nodes, "amax", include_self=False)


class _ReluMaxPool(torch.autograd.Function):
    """In-place ReLU then the per-polyline scatter max-pool, with one backward for both.

    Backward routes each polyline's gradient to the nodes that attain its max. PyTorch's own ``amax`` backward
    splits the gradient evenly among ties, which costs a gather, an equality, a tie count (scatter_add) and a
    division over all ``[V, D]`` nodes. Ties only happen at 0 (where the ReLU's backward zeroes the gradient) or
    with probability ~0 otherwise, so giving every attaining node the full gradient is the same gradient at a
    fraction of the cost. Fusing the ReLU also lets the two gradients of the node features (from the pool and
    from the next layer) be summed and masked in two passes, and spares the last layer the ReLU's backward: a
    node attains a positive max only if it is positive, and where the max is 0 the gradient is dropped at the
    polyline, before it is spread over the nodes.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: torch.autograd.function.FunctionCtx, x: torch.Tensor, vector_polyline: torch.Tensor,
        index: torch.Tensor, num_polylines: int,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        out = x.relu_()
        pooled = _scatter_max(out, index, num_polylines)
        ctx.mark_dirty(out)
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(out, vector_polyline, pooled)
        return out, pooled

    @staticmethod
    def backward(  # type: ignore[override]
        ctx: torch.autograd.function.FunctionCtx, grad_out: torch.Tensor | None, grad_pooled: torch.Tensor | None
    ) -> tuple[torch.Tensor | None, None, None, None]:
        out, vector_polyline, pooled = ctx.saved_tensors  # type: ignore[attr-defined]
        if grad_pooled is None:  # only the node features were used
            grad = None if grad_out is None else torch.ops.aten.threshold_backward(grad_out, out, 0.0)
            return grad, None, None, None
        # The comparison is written as floats into the gathered maxima: multiplying by a bool mask instead
        # promotes it element by element, a slow path on CPU.
        attains = pooled.index_select(0, vector_polyline)
        torch.eq(out, attains, out=attains)
        if grad_out is None:
            spread = grad_pooled.mul(pooled > 0).index_select(0, vector_polyline)
            return spread.mul_(attains), None, None, None
        total = torch.addcmul(grad_out, grad_pooled.index_select(0, vector_polyline), attains, out=attains)
        return torch.ops.aten.threshold_backward(total, out, 0.0), None, None, None


def weight_grad(grad: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
    """``grad^T @ inputs`` for ``[V, out]`` and ``[V, in]``, the reduction over ``V`` split over the intra-op threads.

    One slice of the vectors per thread in a batched GEMM, then a sum of the per-thread ``[out, in]`` products: a
    single GEMM with a long reduction and a small output does not keep two threads busy. On one thread, or for
    fewer than :data:`_SPLIT_MIN_ROWS` vectors, or off the CPU (a GPU's GEMM has no such limit), it is the plain
    GEMM.
    """
    threads, rows = torch.get_num_threads(), grad.shape[0]
    if grad.device.type != "cpu" or threads < 2 or rows < _SPLIT_MIN_ROWS:
        return grad.t().mm(inputs)
    per_thread = rows // threads
    split = per_thread * threads
    parts = torch.bmm(
        grad[:split].view(threads, per_thread, -1).transpose(1, 2), inputs[:split].view(threads, per_thread, -1)
    )
    total = parts.sum(0)
    return total.addmm_(grad[split:].t(), inputs[split:]) if split < rows else total


def _project(
    h: torch.Tensor, weight: torch.Tensor, base: torch.Tensor, vector_polyline: torch.Tensor | None
) -> torch.Tensor:
    if vector_polyline is None:
        return torch.addmm(base, h, weight.t())
    # The GEMM accumulates into the gathered rows in place: a separate add would be one more pass over
    # [V, hidden], and an out-of-place addmm one more copy.
    return base.index_select(0, vector_polyline).addmm_(h, weight.t())


class _ProjectNodes(torch.autograd.Function):
    """``z = h W^T + base``, ``base`` a row per polyline gathered by ``vector_polyline`` (or the bias, broadcast).

    Its backward is autograd's but for the weight gradient, which goes through :func:`weight_grad`.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: torch.autograd.function.FunctionCtx, h: torch.Tensor, weight: torch.Tensor, base: torch.Tensor,
        vector_polyline: torch.Tensor | None,
    ) -> torch.Tensor:
        ctx.save_for_backward(h, weight)
        # The index is an input that needs no gradient, so it may live on ctx (save_for_backward takes no None).
        ctx.vector_polyline = vector_polyline  # type: ignore[attr-defined]
        ctx.num_base_rows = base.shape[0]  # type: ignore[attr-defined]
        return _project(h, weight, base, vector_polyline)

    @staticmethod
    def backward(  # type: ignore[override]
        ctx: torch.autograd.function.FunctionCtx, grad: torch.Tensor
    ) -> tuple[torch.Tensor | None, torch.Tensor, torch.Tensor, None]:
        h, weight = ctx.saved_tensors  # type: ignore[attr-defined]
        vector_polyline: torch.Tensor | None = ctx.vector_polyline  # type: ignore[attr-defined]
        grad_h = grad.mm(weight) if ctx.needs_input_grad[0] else None  # type: ignore[attr-defined]
        if vector_polyline is None:
            grad_base = grad.sum(0)
        else:
            rows: int = ctx.num_base_rows  # type: ignore[attr-defined]
            grad_base = grad.new_zeros(rows, grad.shape[1]).index_add_(0, vector_polyline, grad)
        return grad_h, weight_grad(grad, h), grad_base, None


def project_nodes(
    h: torch.Tensor, weight: torch.Tensor, base: torch.Tensor, vector_polyline: torch.Tensor | None = None
) -> torch.Tensor:
    """``h W^T + base[vector_polyline]`` (``+ base`` when ``vector_polyline`` is None, ``base`` then the bias).

    Every operand is taken in autocast's dtype under autocast (bfloat16), as ``nn.Linear`` would run it, else in
    ``base``'s. Under autograd through :class:`_ProjectNodes`; without it (inference, export) plain ops.
    """
    if torch.is_autocast_enabled(h.device.type):
        base = base.to(torch.get_autocast_dtype(h.device.type))
    h, weight = h.to(base.dtype), weight.to(base.dtype)
    if torch.is_grad_enabled() and (h.requires_grad or weight.requires_grad or base.requires_grad):
        z: torch.Tensor = _ProjectNodes.apply(h, weight, base, vector_polyline)  # type: ignore[no-untyped-call]
        return z
    return _project(h, weight, base, vector_polyline)


# torch.compiler.is_exporting is newer than the oldest torch we support (2.4); its export traces with dynamo,
# which is_compiling sees, and with fake tensors, which the dispatch-mode check sees.
_is_exporting = getattr(torch.compiler, "is_exporting", lambda: False)


def _native(x: torch.Tensor, weight: torch.Tensor) -> bool:
    """Whether layers of ``weight.shape[0]`` features on ``x`` run on :mod:`vectornet.kernels` (else torch ops).

    They do in eager float32 on the CPU, not under autocast, tracing or export, nor under a dispatch mode (such as
    the FLOP counter), which would not see the kernels' GEMMs. Under ``torch.compile`` see :func:`_compiled_native`.
    """
    return (
        _float32_cpu(x, weight) and all(type(t) in (torch.Tensor, nn.Parameter) for t in (x, weight))
        and not torch.jit.is_tracing()  # type: ignore[attr-defined,no-untyped-call]
        and not torch.compiler.is_compiling() and _get_current_dispatch_mode() is None
        and kernels.available(weight.shape[0])
    )


def _float32_cpu(x: torch.Tensor, weight: torch.Tensor) -> bool:
    return (x.device.type == "cpu" and x.dtype == torch.float32 and weight.dtype == torch.float32
            and not torch.is_autocast_enabled("cpu") and not _is_exporting() and not torch.onnx.is_in_onnx_export())


@torch.compiler.assume_constant_result  # type: ignore[untyped-decorator]
def _kernels_available(features: int) -> bool:
    return kernels.available(features)


def _compiled_native(x: torch.Tensor, weight: torch.Tensor) -> bool:
    """Whether a graph that ``torch.compile`` captures runs the subgraph as :func:`native_subgraph`'s one op.

    Only for inference (the op has no backward), in float32 on the CPU and not for export: ONNX has no such op.
    Whether the kernels load is read once, when the graph is captured.
    """
    return (torch.compiler.is_compiling() and not torch.is_grad_enabled() and _float32_cpu(x, weight)
            and _kernels_available(weight.shape[0]))


class _NativeLayer(torch.autograd.Function):
    """A whole layer, ``relu(layer_norm(h W^T + base))`` and its polyline max-pool, on the native kernels.

    ``base`` is ``[P, hidden]``, a row per polyline, or the ``[hidden]`` bias; the kernel adds it to the GEMM's
    rows, so that no ``[V, hidden]`` gather is written. The kernels' backward gives the pre-LayerNorm gradient
    together with its per-polyline sums, which are ``base``'s gradient; the backward's GEMMs are torch's (the
    weight gradient through :func:`weight_grad`).
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: torch.autograd.function.FunctionCtx, h: torch.Tensor, weight: torch.Tensor, base: torch.Tensor,
        gamma: torch.Tensor, beta: torch.Tensor, offsets: torch.Tensor, eps: float, nodes: bool,
    ) -> tuple[torch.Tensor | None, torch.Tensor]:
        out, xhat, rstd, pooled = kernels.layer_forward(h, weight, base, offsets, gamma, beta, eps, nodes, save=True)
        assert xhat is not None and rstd is not None
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(h, weight, xhat, rstd, gamma, beta, pooled, offsets)
        ctx.per_polyline = base.dim() == 2  # type: ignore[attr-defined]
        return out, pooled

    @staticmethod
    def backward(  # type: ignore[override]
        ctx: torch.autograd.function.FunctionCtx, grad_out: torch.Tensor | None, grad_pooled: torch.Tensor | None
    ) -> tuple[torch.Tensor | None, ...]:
        if grad_out is None and grad_pooled is None:
            return (None,) * 8
        h, weight, xhat, rstd, gamma, beta, pooled, offsets = ctx.saved_tensors  # type: ignore[attr-defined]
        grad_z, grad_rows, grad_gamma, grad_beta = kernels.norm_relu_pool_backward(
            xhat, rstd, offsets, gamma, beta, pooled, grad_out, grad_pooled
        )
        grad_base = grad_rows if ctx.per_polyline else grad_rows.sum(0)  # type: ignore[attr-defined]
        grad_h = grad_z.mm(weight) if ctx.needs_input_grad[0] else None  # type: ignore[attr-defined]
        return grad_h, weight_grad(grad_z, h), grad_base, grad_gamma, grad_beta, None, None, None


def relu_max_pool(
    x: torch.Tensor, vector_polyline: torch.Tensor, num_polylines: int, index: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(relu(x), per-polyline max of relu(x))`` for ``[V, D]`` pre-activations, ReLU in place.

    One scatter (no padding, no loop); only a polyline's own vectors take part, and a polyline without vectors
    pools to zeros. ``index`` is ``vector_polyline`` expanded to ``[V, D]`` (made here when not given). Without
    autograd (inference, export) it is two plain ops.
    """
    if index is None:
        index = vector_polyline.unsqueeze(1).expand_as(x)
    if torch.is_grad_enabled() and x.requires_grad:
        out, pooled = _ReluMaxPool.apply(x, vector_polyline, index, num_polylines)  # type: ignore[no-untyped-call]
        return out, pooled
    out = x.relu_()
    return out, _scatter_max(out, index, num_polylines)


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
        self, h: torch.Tensor, pooled: torch.Tensor | None, vector_polyline: torch.Tensor, num_polylines: int,
        index: torch.Tensor | None = None, offsets: torch.Tensor | None = None, nodes: bool = True,
    ) -> tuple[torch.Tensor | None, torch.Tensor]:
        """``(node features [V, hidden], pooled features [num_polylines, hidden])`` of this layer.

        ``index`` is ``vector_polyline`` expanded to ``[V, hidden]`` and ``offsets`` its
        :func:`vectornet.kernels.polyline_offsets`, both shared by the layers of a subgraph; given ``offsets``, the
        layer runs on the native kernels (see :func:`_native`). Without ``nodes`` the node features may be None
        (the last layer's, which only its pool is read of).
        """
        norm = self.norm
        node_weight, base = _split_linear(self.linear.weight, self.linear.bias, pooled, self.node_width)
        if offsets is not None:
            if torch.is_grad_enabled() and any(t.requires_grad for t in (h, node_weight, base, norm.weight, norm.bias)):
                out, pooled_out = _NativeLayer.apply(  # type: ignore[no-untyped-call]
                    h, node_weight, base, norm.weight, norm.bias, offsets, norm.eps, nodes
                )
            else:
                out, _, _, pooled_out = kernels.layer_forward(
                    h, node_weight, base, offsets, norm.weight, norm.bias, norm.eps, nodes, save=False
                )
            return out, pooled_out
        z = project_nodes(h, node_weight, base, None if pooled is None else vector_polyline)
        # The in-place ReLU is safe: layer_norm saves its input and statistics for backward, not its output.
        normed = F.layer_norm(z, norm.normalized_shape, norm.weight, norm.bias, norm.eps)
        return relu_max_pool(normed, vector_polyline, num_polylines, index)


def _split_linear(
    weight: torch.Tensor, bias: torch.Tensor, pooled: torch.Tensor | None, node_width: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(W_h, base)`` of a layer's Linear on ``[h; g]``: ``base = W_g g + b`` per polyline, or ``b`` if no ``g``."""
    if pooled is None:
        return weight, bias
    return weight[:, :node_width], torch.addmm(bias, pooled, weight[:, node_width:].t())


def _by_polyline(
    vectors: torch.Tensor, vector_polyline: torch.Tensor, num_polylines: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(vectors, vector_polyline, offsets)`` with each polyline's vectors one run of rows, as the kernels take them.

    Every :class:`~vectornet.data.sample.Batch` has them so; other input is sorted (stably), which changes no
    polyline feature.
    """
    offsets = kernels.polyline_offsets(vector_polyline, num_polylines)
    if offsets is None:
        order = torch.argsort(vector_polyline, stable=True)
        vectors, vector_polyline = vectors[order], vector_polyline[order]
        offsets = kernels.polyline_offsets(vector_polyline, num_polylines)
        assert offsets is not None
    return vectors, vector_polyline, offsets


def _native_subgraph(
    vectors: torch.Tensor, vector_polyline: torch.Tensor, num_polylines: int, weights: list[torch.Tensor],
    biases: list[torch.Tensor], gammas: list[torch.Tensor], betas: list[torch.Tensor], eps: list[float],
) -> torch.Tensor:
    """A :class:`PolylineSubgraph`'s ``[num_polylines, hidden]`` polyline features for inference, on the kernels.

    One call of :func:`vectornet.kernels.subgraph_forward`; the layers' parameters come in layer order.
    """
    vectors, _, offsets = _by_polyline(vectors, vector_polyline, num_polylines)
    return kernels.subgraph_forward(vectors, offsets, weights, biases, gammas, betas, eps)


# torch.compile cannot trace the kernels (a ctypes call) and would break its graph there; as an op, a compiled
# inference graph calls them like any other kernel (see _compiled_native). It has no backward.
native_subgraph = torch.library.custom_op(
    "vectornet::native_subgraph", _native_subgraph, mutates_args=(), device_types="cpu"
)


@native_subgraph.register_fake  # type: ignore[misc]
def _native_subgraph_shape(
    vectors: torch.Tensor, vector_polyline: torch.Tensor, num_polylines: int, weights: list[torch.Tensor],
    biases: list[torch.Tensor], gammas: list[torch.Tensor], betas: list[torch.Tensor], eps: list[float],
) -> torch.Tensor:
    return vectors.new_empty(num_polylines, weights[-1].shape[0])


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
        first_weight = cast(SubgraphLayer, self.layers[0]).linear.weight
        if _compiled_native(vectors, first_weight):
            out: torch.Tensor = torch.ops.vectornet.native_subgraph(vectors, vector_polyline, num_polylines,
                                                                    *self._parameter_lists())
            return out
        offsets = None
        if _native(vectors, first_weight):
            parameters = self._parameter_lists()
            tensors = [vectors, *(t for group in parameters[:4] for t in group)]
            if not (torch.is_grad_enabled() and any(t.requires_grad for t in tensors)):
                return _native_subgraph(vectors, vector_polyline, num_polylines, *parameters)
            vectors, vector_polyline, offsets = _by_polyline(vectors, vector_polyline, num_polylines)
        index = vector_polyline.unsqueeze(1).expand(-1, self.hidden)
        last = len(self.layers) - 1
        h: torch.Tensor | None = vectors
        pooled: torch.Tensor | None = None
        for i, layer in enumerate(self.layers):
            assert h is not None  # only the last layer may skip its node features
            h, pooled = layer(h, pooled, vector_polyline, num_polylines, index, offsets, nodes=i < last)
        assert pooled is not None
        return pooled

    def _parameter_lists(
        self,
    ) -> tuple[list[torch.Tensor], list[torch.Tensor], list[torch.Tensor], list[torch.Tensor], list[float]]:
        """The layers' Linear weights and biases, LayerNorm weights and biases, and epsilons, in layer order."""
        layers = [cast(SubgraphLayer, layer) for layer in self.layers]
        return ([layer.linear.weight for layer in layers], [layer.linear.bias for layer in layers],
                [layer.norm.weight for layer in layers], [layer.norm.bias for layer in layers],
                [layer.norm.eps for layer in layers])
