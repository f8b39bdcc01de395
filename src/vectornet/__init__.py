"""VectorNet: vectorized HD maps and agent dynamics for motion forecasting (Gao et al., CVPR 2020)."""

from __future__ import annotations

__version__ = "0.1.0"
__all__ = ["__version__"]
