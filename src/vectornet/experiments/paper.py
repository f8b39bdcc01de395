"""The paper's reported numbers (Gao et al., CVPR 2020, §4, Tables 1-5), to print beside ours.

Metrics are in metres: ``(DE@1s, DE@2s, DE@3s, ADE)`` per dataset. "inhouse" is Waymo's in-house
dataset (2.2M training trajectories); our stand-in for it is Waymo Open Motion under the same protocol.
"""

from __future__ import annotations

from typing import Final

Quad = tuple[float, float, float, float]  # DE@1s, DE@2s, DE@3s, ADE
QUAD_KEYS: Final = ("DE@1s", "DE@2s", "DE@3s", "ADE")

# Table 1: (resolution, kernel, crop) -> {dataset: quad}.
TABLE1: Final[dict[tuple[int, int, str], dict[str, Quad]]] = {
    (100, 3, "1x1"): {"inhouse": (0.63, 0.94, 1.32, 0.82), "argoverse1": (1.14, 2.80, 5.19, 2.21)},
    (200, 3, "1x1"): {"inhouse": (0.57, 0.86, 1.21, 0.75), "argoverse1": (1.11, 2.72, 4.96, 2.15)},
    (400, 3, "1x1"): {"inhouse": (0.55, 0.82, 1.16, 0.72), "argoverse1": (1.12, 2.72, 4.94, 2.16)},
    (400, 3, "3x3"): {"inhouse": (0.50, 0.77, 1.09, 0.68), "argoverse1": (1.09, 2.62, 4.81, 2.08)},
    (400, 3, "5x5"): {"inhouse": (0.50, 0.76, 1.08, 0.67), "argoverse1": (1.09, 2.60, 4.70, 2.08)},
    (400, 3, "traj"): {"inhouse": (0.47, 0.71, 1.00, 0.63), "argoverse1": (1.05, 2.48, 4.49, 1.96)},
    (400, 5, "1x1"): {"inhouse": (0.54, 0.81, 1.16, 0.72), "argoverse1": (1.10, 2.63, 4.75, 2.13)},
    (400, 7, "1x1"): {"inhouse": (0.53, 0.81, 1.16, 0.72), "argoverse1": (1.10, 2.63, 4.74, 2.13)},
}

# Table 2: (context, node completion) -> {dataset: quad}; "none" was trained without node completion.
TABLE2: Final[dict[tuple[str, bool], dict[str, Quad]]] = {
    ("none", False): {"inhouse": (0.77, 0.99, 1.29, 0.92), "argoverse1": (1.29, 2.98, 5.24, 2.36)},
    ("map", False): {"inhouse": (0.57, 0.81, 1.11, 0.72), "argoverse1": (0.95, 2.18, 3.94, 1.75)},
    ("map+agents", False): {"inhouse": (0.55, 0.78, 1.05, 0.70), "argoverse1": (0.94, 2.14, 3.84, 1.72)},
    ("map", True): {"inhouse": (0.55, 0.78, 1.07, 0.70), "argoverse1": (0.94, 2.11, 3.77, 1.70)},
    ("map+agents", True): {"inhouse": (0.53, 0.74, 1.00, 0.66), "argoverse1": (0.92, 2.06, 3.67, 1.66)},
}

# Table 3: (subgraph depth, subgraph width, global depth, global width) -> {dataset: DE@3s}.
TABLE3: Final[dict[tuple[int, int, int, int], dict[str, float]]] = {
    (1, 64, 1, 64): {"inhouse": 1.09, "argoverse1": 3.89},
    (3, 64, 1, 64): {"inhouse": 1.00, "argoverse1": 3.67},
    (3, 128, 1, 64): {"inhouse": 1.00, "argoverse1": 3.93},
    (3, 64, 2, 64): {"inhouse": 0.99, "argoverse1": 3.69},
    (3, 64, 2, 256): {"inhouse": 1.02, "argoverse1": 3.69},
}

# Table 4: name -> (GFLOPs per target, parameters, {dataset: DE@3s}); decoder excluded.
TABLE4: Final[dict[str, tuple[float, float, dict[str, float]]]] = {
    "R18-k3-c1-r100": (0.66, 246e3, {"inhouse": 1.32, "argoverse1": 5.19}),
    "R18-k3-c1-r200": (2.64, 246e3, {"inhouse": 1.21, "argoverse1": 4.95}),
    "R18-k3-c1-r400": (10.56, 246e3, {"inhouse": 1.16, "argoverse1": 4.96}),
    "R18-k5-c1-r400": (15.81, 509e3, {"inhouse": 1.16, "argoverse1": 4.75}),
    "R18-k7-c1-r400": (23.67, 902e3, {"inhouse": 1.16, "argoverse1": 4.74}),
    "R18-k3-c3-r400": (10.56, 246e3, {"inhouse": 1.09, "argoverse1": 4.81}),
    "R18-k3-c5-r400": (10.56, 246e3, {"inhouse": 1.08, "argoverse1": 4.70}),
    "R18-k3-t-r400": (10.56, 246e3, {"inhouse": 1.00, "argoverse1": 4.49}),
    "VectorNet w/o aux.": (0.041, 72e3, {"inhouse": 1.05, "argoverse1": 3.84}),
    "VectorNet w aux.": (0.041, 72e3, {"inhouse": 1.00, "argoverse1": 3.67}),
}
PAPER_VECTORNET_GFLOPS: Final = 0.041
PAPER_VECTORNET_PARAMS: Final = 72e3

# Table 5 (Argoverse *test* set, K=1): name -> (DE@3s, ADE). The best ConvNet and VectorNet without node
# completion are not in Table 5; their validation numbers come from Tables 1, 2 and 4.
TABLE5: Final[dict[str, tuple[float, float]]] = {
    "Constant Velocity": (7.89, 3.53),
    "Nearest Neighbor": (7.88, 3.45),
    "LSTM ED": (4.95, 2.15),
    "best ConvNet (R18-k3-t-r400, val)": (4.49, 1.96),
    "VectorNet w/o node compl. (val)": (3.84, 1.72),
    "VectorNet": (4.01, 1.81),
}
# The paper's in-house dataset has 2.2M training trajectories; Argoverse 211K training sequences.
PAPER_TRAIN_SIZE: Final = {"inhouse": 2.2e6, "argoverse1": 211e3}


def paper_dataset(name: str) -> str:
    """The paper's column our dataset is compared with ("waymo" stands in for the in-house data)."""
    return "inhouse" if name == "waymo" else "argoverse1"


def convnet_name(resolution: int, kernel: int, crop: str) -> str:
    """Table 4's name of a ConvNet variant, e.g. ``R18-k3-c1-r100`` or ``R18-k3-t-r400``."""
    c = "t" if crop == "traj" else f"c{crop.split('x')[0]}"
    return f"R18-k{kernel}-{c}-r{resolution}"
