"""The paper's experiments (§4): baselines, rasterized ConvNet, ablations, FLOPs and the results report."""
