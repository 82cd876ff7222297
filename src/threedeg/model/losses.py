"""The losses of docs/design.md, "The equations" (PyTorch), in their corrected forms."""

from __future__ import annotations

import math

import torch
from torch.nn import functional as F


def triplet_loss(q_anchor: torch.Tensor, q_pos: torch.Tensor, q_neg: torch.Tensor,
                 margin: float = 0.5) -> torch.Tensor:
    """mean over the batch of max(0, ‖q_A − q_S‖² − ‖q_A − q_D‖² + m) (the paper drops the max)."""
    d_pos = torch.sum((q_anchor - q_pos) ** 2, dim=-1)
    d_neg = torch.sum((q_anchor - q_neg) ** 2, dim=-1)
    return torch.clamp(d_pos - d_neg + margin, min=0.0).mean()


def yaw_loss(cos_sin: torch.Tensor, delta_theta: torch.Tensor) -> torch.Tensor:
    """mean of ½[(y₀ − cos δθ)² + (y₁ − sin δθ)²]."""
    return 0.5 * ((cos_sin[:, 0] - torch.cos(delta_theta)) ** 2
                  + (cos_sin[:, 1] - torch.sin(delta_theta)) ** 2).mean()


def smooth_labels(labels: torch.Tensor, n_classes: int, smoothing: float) -> torch.Tensor:
    """y' = y(1 − a) + a/N."""
    y = F.one_hot(labels, n_classes).to(torch.float32)
    return y * (1.0 - smoothing) + smoothing / n_classes


def multiclass_hinge_loss(scores: torch.Tensor, labels: torch.Tensor, smoothing: float = 0.0) -> torch.Tensor:
    """Σ_{j≠l} max(0, s_j − s_l + 1) over the wrong classes j of label l, on label-smoothed targets.

    With smoothed targets y', each class l takes the role of the true label with weight y'_l:
    L = Σ_l y'_l Σ_{j≠l} max(0, s_j − s_l + 1), which is the plain hinge for a = 0. Mean over the batch.
    """
    n = scores.shape[1]
    y = smooth_labels(labels, n, smoothing)
    margins = torch.clamp(scores[:, None, :] - scores[:, :, None] + 1.0, min=0.0)  # [b, l, j]
    margins = margins * (1.0 - torch.eye(n, device=scores.device))[None]
    return (y * margins.sum(dim=2)).sum(dim=1).mean()


def correlation_yaw_loss(corr: torch.Tensor, shift: torch.Tensor, temperature: float = 0.05,
                         sigma_cols: float = 1.0) -> torch.Tensor:
    """Cross-entropy over column shifts for 3deg-eq: softmax(c/τ) against a circular Gaussian of width
    sigma_cols around the true (fractional) shift. Mean over the batch."""
    n = corr.shape[-1]
    k = torch.arange(n, device=corr.device, dtype=corr.dtype)
    d = torch.remainder(k[None, :] - shift[:, None] + n / 2, n) - n / 2
    target = torch.exp(-0.5 * (d / sigma_cols) ** 2)
    target = target / target.sum(dim=1, keepdim=True)
    return -(target * F.log_softmax(corr / temperature, dim=-1)).sum(dim=1).mean()


def yaw_to_shift(delta_theta: torch.Tensor, cols: int) -> torch.Tensor:
    """δθ → column shift k with w_place = roll(w_query, k): k = −δθ·W/2π (mod W)."""
    return torch.remainder(-delta_theta * cols / (2.0 * math.pi), cols)
