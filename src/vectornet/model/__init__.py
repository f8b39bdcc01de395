"""The VectorNet model: polyline subgraphs, global interaction graph, decoders."""

from vectornet.model.params import count_parameters
from vectornet.model.vectornet import ModelConfig, Prediction, VectorNet

__all__ = ["ModelConfig", "Prediction", "VectorNet", "count_parameters"]
