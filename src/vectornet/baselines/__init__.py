"""Baselines of the paper's experiments: constant velocity, nearest neighbour, LSTM ED, rasterized ConvNet."""

from vectornet.baselines.constant_velocity import constant_velocity, constant_velocity_batch
from vectornet.baselines.lstm import LSTMEncoderDecoder, trajectory_mse
from vectornet.baselines.nearest_neighbor import NearestNeighbor
from vectornet.baselines.raster import rasterize
from vectornet.baselines.raster_model import RasterConfig, RasterConvNet
from vectornet.baselines.resnet import ResNet18, ResNetConfig

__all__ = [
    "LSTMEncoderDecoder",
    "NearestNeighbor",
    "RasterConfig",
    "RasterConvNet",
    "ResNet18",
    "ResNetConfig",
    "constant_velocity",
    "constant_velocity_batch",
    "rasterize",
    "trajectory_mse",
]
