"""The model through ``torch.compile``: the fastest runtime for small batches on a CPU.

:class:`CompiledModel` wraps a :class:`~vectornet.model.vectornet.VectorNet` and is called like it
(``Batch -> Prediction``). It compiles once, with dynamic shapes (any number of scenes, polylines and vectors),
on the first call; later calls of any batch size reuse that graph. Inductor's C++ wrapper (``cpp_wrapper``)
replaces the Python code that launches each fused kernel, which is most of a batch-1 forward's time
(benchmarks/results/model_speed.md). Compiling needs a C++ compiler on the machine (and Triton on a GPU) and
takes 10-30 s; it pays off for a long evaluation or a serving process, not for one call.
"""

from __future__ import annotations

from typing import Any, Final

import torch
from torch import nn

from vectornet.data.sample import Batch
from vectornet.model.vectornet import Prediction, VectorNet

# Inductor options: the C++ wrapper launches the kernels (no per-kernel Python).
COMPILE_OPTIONS: Final = {"cpp_wrapper": True}


class CompiledModel(nn.Module):
    """``model`` compiled for inference by ``torch.compile`` (dynamic shapes, C++ wrapper), in eval mode.

    Training is not compiled: :meth:`train` with ``True`` is refused, since the compiled graph is the inference
    path (no node completion). ``config`` is the wrapped model's.
    """

    def __init__(self, model: VectorNet) -> None:
        super().__init__()
        self.model = model.eval()
        self.config = model.config
        # The bound method is compiled, not the module, so the parameters stay registered once (under ``model``).
        self._compiled: Any = torch.compile(model.forward, dynamic=True, options=dict(COMPILE_OPTIONS))
        super().train(False)

    def train(self, mode: bool = True) -> CompiledModel:
        """Only eval mode exists (``train(False)``); ``train(True)`` raises ``ValueError``."""
        if mode:
            raise ValueError("a CompiledModel runs inference only; train the VectorNet it wraps instead")
        return super().train(False)

    def forward(self, batch: Batch) -> Prediction:
        """The wrapped model's forward, compiled on the first call."""
        # The global layout reads the largest scene size with .item(): traced as a symbolic size, no graph break.
        with torch._dynamo.config.patch(capture_scalar_outputs=True):
            prediction: Prediction = self._compiled(batch)
        return prediction
