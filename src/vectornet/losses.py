"""Training objective ``L = L_traj + α L_node`` (paper §3.5).

``L_traj`` is the negative log-likelihood of the ground-truth future under the predicted per-step isotropic
Gaussians, averaged over the valid future steps of the batch (``future_valid``). Beyond the paper, with ``K > 1``
modes it is **winner-takes-all**: only the mode closest to the ground truth (smallest mean displacement over the
valid steps, chosen without gradient) gets the NLL, and the mode logits get a cross-entropy towards that mode.
WTA is chosen over a mixture NLL because it keeps every mode a sharp hypothesis (a mixture lets modes average
and collapse under a small batch) and because the selected mode is what minADE/minFDE evaluate; with ``K = 1`` it
is exactly the paper's loss (the cross-entropy of a single logit is 0).

``L_node`` is the Huber loss (δ = 1) between the recovered and the original features of the masked polylines,
averaged over their elements; it is 0 when nothing is masked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import torch
import torch.nn.functional as F

from vectornet.data.sample import Batch
from vectornet.model.vectornet import Prediction

_LOG_2PI: Final = math.log(2.0 * math.pi)


@dataclass
class LossOutput:
    """The total loss and its two terms (scalar tensors; ``total`` is the one to backpropagate)."""

    total: torch.Tensor
    traj: torch.Tensor
    node: torch.Tensor


def gaussian_nll(positions: torch.Tensor, log_scale: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-step NLL of ``target`` [..., T, 2] under isotropic 2-D Gaussians ``N(positions, exp(log_scale)² I)``."""
    squared = (positions - target).square().sum(-1)
    return 0.5 * squared * torch.exp(-2.0 * log_scale) + 2.0 * log_scale + _LOG_2PI


def trajectory_loss(
    pred: Prediction, future: torch.Tensor, future_valid: torch.Tensor, nll_beta: float = 0.0
) -> torch.Tensor:
    """``L_traj``: winner-takes-all Gaussian NLL over the valid steps plus the mode cross-entropy (K > 1).

    ``nll_beta > 0`` weights each step's NLL by ``σ^(2β)`` without gradient (β-NLL, Seitzer et al., ICLR 2022):
    the mean's gradient then scales as ``1/σ^(2-2β)`` instead of ``1/σ²``, so steps the model is unsure of
    (the long horizons, early in training) still pull the mean. ``0`` is the paper's plain NLL.
    """
    valid = future_valid.to(pred.trajectories.dtype)  # [B, T]
    steps = valid.sum()
    with torch.no_grad():
        distance = torch.linalg.vector_norm(pred.trajectories - future.unsqueeze(1), dim=-1)  # [B, K, T]
        best = (distance * valid.unsqueeze(1)).sum(-1).argmin(1)  # same argmin as the masked mean
    rows = torch.arange(best.shape[0], device=best.device)
    log_scale = pred.log_scale[rows, best]
    nll = gaussian_nll(pred.trajectories[rows, best], log_scale, future)  # [B, T]
    if nll_beta:
        nll = nll * torch.exp(2.0 * nll_beta * log_scale.detach())
    loss = (nll * valid).sum() / steps.clamp(min=1.0)
    if pred.mode_logits.shape[1] > 1:
        has_future = future_valid.any(1)
        cross_entropy = F.cross_entropy(pred.mode_logits, best, reduction="none")
        loss = loss + (cross_entropy * has_future).sum() / has_future.sum().clamp(min=1)
    return loss


def node_loss(pred: Prediction) -> torch.Tensor:
    """``L_node``: Huber loss of the recovered masked features; 0 without node completion or masked nodes."""
    if pred.node_pred is None or pred.node_target is None or pred.node_pred.numel() == 0:
        return pred.trajectories.new_zeros(())
    return F.huber_loss(pred.node_pred, pred.node_target, delta=1.0)


def vectornet_loss(pred: Prediction, batch: Batch, alpha: float = 1.0, nll_beta: float = 0.0) -> LossOutput:
    """``L = L_traj + alpha * L_node`` for a batch (the paper uses ``alpha = 1`` and ``nll_beta = 0``)."""
    traj = trajectory_loss(pred, batch.future, batch.future_valid, nll_beta)
    node = node_loss(pred)
    return LossOutput(total=traj + alpha * node, traj=traj, node=node)
