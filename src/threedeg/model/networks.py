"""The descriptor, yaw-head and classifier networks (PyTorch; training and export only).

Variants (docs/design.md, "The equations"):
- ``oreos``: conv stack → flatten → two FC → (q, w), q L2-normalised; yaw head on (w_query, w_candidate).
- ``3deg``: the same plus the classifier on q (straight / junction / turn).
- ``3deg-eq``: circular padding along azimuth and no stride or pooling along it, so the conv stack is
  exactly equivariant to column shifts; a per-column FC (1×1 conv) gives per-column features; q is their
  GeM pool over columns (exactly shift-invariant), then FC and L2; w is a compressed per-column map whose
  circular cross-correlation gives the yaw (threedeg.model.yaw), so it needs no yaw head.

The input encoding (threedeg.model.config.InputEncoding) is part of the network, hence of the ONNX graph.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from threedeg.model.config import NetConfig


def pad_image(x: torch.Tensor, pad_rows: int, pad_cols: int, circular: bool) -> torch.Tensor:
    """Zero padding along elevation; circular (wrap-around) or zero padding along azimuth.

    Done with concatenation rather than F.pad(mode="circular") so that it exports to any ONNX opset.
    """
    if pad_cols:
        if circular:
            x = torch.cat([x[..., -pad_cols:], x, x[..., :pad_cols]], dim=-1)
        else:
            x = F.pad(x, (pad_cols, pad_cols, 0, 0))
    if pad_rows:
        x = F.pad(x, (0, 0, pad_rows, pad_rows))
    return x


class EncodeRange(nn.Module):
    """Range image (B, H, W) with EMPTY = −1 → (B, 2, H, W): normalised log-range and a return mask."""

    def __init__(self, range_max_m: float):
        super().__init__()
        self.scale = 1.0 / math.log1p(range_max_m)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        valid = (image > 0).to(image.dtype)
        r = torch.clamp(image, min=0.0)
        return torch.stack([torch.log1p(r) * self.scale * valid, valid], dim=1)


class ConvStack(nn.Module):
    def __init__(self, cfg: NetConfig, in_channels: int = 2):
        super().__init__()
        self.cfg = cfg
        self.convs = nn.ModuleList()
        c_in = in_channels
        for i, (c, k) in enumerate(zip(cfg.conv_channels, cfg.conv_kernels)):
            stride = (cfg.first_stride_rows, 1) if i == 0 else (1, 1)
            self.convs.append(nn.Conv2d(c_in, c, k, stride=stride))
            c_in = c
        self.circular = cfg.padding == "circular"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for conv, pool in zip(self.convs, self.cfg.pools):
            k = conv.kernel_size[0]
            x = F.relu(conv(pad_image(x, k // 2, k // 2, self.circular)))
            if pool[0] > 1 or pool[1] > 1:
                x = F.max_pool2d(x, kernel_size=tuple(pool), stride=tuple(pool), ceil_mode=True)
        return x


class DescriptorNet(nn.Module):
    """Range image (B, H, W) → (q (B, Dq) L2-normalised, w).

    w is (B, w_dim) for oreos/3deg and (B, w_dim, W) for 3deg-eq, normalised to unit Frobenius norm so that
    the correlation peak is a cosine.
    """

    def __init__(self, cfg: NetConfig, rows: int, cols: int, range_max_m: float = 100.0):
        super().__init__()
        self.cfg = cfg
        self.rows, self.cols = rows, cols
        self.encode = EncodeRange(range_max_m)
        self.convs = ConvStack(cfg)
        with torch.no_grad():
            c, h, w = self.convs(torch.zeros(1, 2, rows, cols)).shape[1:]
        if cfg.equivariant:
            if w != cols:
                raise ValueError("3deg-eq must keep the azimuth axis: no column stride or pooling")
            self.column_fc = nn.Conv1d(c * h, cfg.fc_hidden, 1)
            pooled = cfg.fc_hidden
            if cfg.q_pool == "gem+spectrum":
                # |DFT| over azimuth at frequencies 1..F (0 is the mean, covered by GeM) as fixed matmuls,
                # which export to any ONNX opset; a circular shift changes only the phase.
                k = torch.arange(cols, dtype=torch.float64)[:, None]
                f = torch.arange(1, cfg.spectrum_freqs + 1, dtype=torch.float64)[None, :]
                ang = 2.0 * math.pi * k * f / cols
                self.register_buffer("dft_cos", (torch.cos(ang) / cols).float(), persistent=False)
                self.register_buffer("dft_sin", (torch.sin(ang) / cols).float(), persistent=False)
                pooled += cfg.fc_hidden * cfg.spectrum_freqs
            self.q_fc = nn.Linear(pooled, cfg.q_dim)
            self.w_fc = nn.Conv1d(cfg.fc_hidden, cfg.w_dim, 1)
            self.gem_p = nn.Parameter(torch.tensor(float(cfg.gem_p)))
        else:
            self.fc1 = nn.Linear(c * h * w, cfg.fc_hidden)
            self.fc2 = nn.Linear(cfg.fc_hidden, cfg.q_dim + cfg.w_dim)

    def forward(self, image: torch.Tensor):
        x = self.convs(self.encode(image))
        if self.cfg.equivariant:
            b, c, h, w = x.shape
            cols = F.relu(self.column_fc(x.reshape(b, c * h, w)))  # (B, hidden, W), per column
            p = torch.clamp(self.gem_p, min=1.0)
            pooled = torch.mean(torch.clamp(cols, min=1e-6) ** p, dim=-1) ** (1.0 / p)  # GeM over azimuth
            if self.cfg.q_pool == "gem+spectrum":
                re = cols @ self.dft_cos
                im = cols @ self.dft_sin
                mag = torch.sqrt(re * re + im * im + 1e-12)  # (B, hidden, F)
                pooled = torch.cat([pooled, torch.flatten(mag, 1)], dim=1)
            q = F.normalize(self.q_fc(pooled), dim=-1)
            wf = self.w_fc(cols)
            wf = wf / (torch.sqrt(torch.sum(wf * wf, dim=(1, 2), keepdim=True)) + 1e-8)
            return q, wf
        h = F.relu(self.fc1(torch.flatten(x, 1)))
        out = self.fc2(h)
        q = F.normalize(out[:, : self.cfg.q_dim], dim=-1)
        return q, out[:, self.cfg.q_dim:]


class YawHead(nn.Module):
    """(w_query, w_candidate) → (cos δθ, sin δθ) through two FC and tanh; decode with atan2(sin, cos).

    Not symmetric: always w_query first (the live scan), w_candidate second (the map place).
    """

    def __init__(self, cfg: NetConfig):
        super().__init__()
        self.fc1 = nn.Linear(2 * cfg.w_dim, cfg.yaw_hidden)
        self.fc2 = nn.Linear(cfg.yaw_hidden, 2)

    def forward(self, w_query: torch.Tensor, w_candidate: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.fc1(torch.cat([w_query, w_candidate], dim=-1)))
        return torch.tanh(self.fc2(h))


class Classifier(nn.Module):
    """q → class scores over (straight, junction, turn) through two FC; softmax gives probabilities."""

    def __init__(self, cfg: NetConfig, n_classes: int = 3):
        super().__init__()
        self.fc1 = nn.Linear(cfg.q_dim, cfg.cls_hidden)
        self.fc2 = nn.Linear(cfg.cls_hidden, n_classes)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.relu(self.fc1(q)))


class ClassifierProbs(nn.Module):
    """The exported classifier: softmax of the scores."""

    def __init__(self, classifier: Classifier):
        super().__init__()
        self.classifier = classifier

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.classifier(q), dim=-1)


class ThreeDEG(nn.Module):
    """All parts of one model variant."""

    def __init__(self, cfg: NetConfig, rows: int, cols: int, range_max_m: float = 100.0):
        super().__init__()
        self.cfg = cfg
        self.descriptor = DescriptorNet(cfg, rows, cols, range_max_m)
        self.yaw_head = None if cfg.equivariant else YawHead(cfg)
        self.classifier = Classifier(cfg) if cfg.has_classifier else None


def correlation_logits(w_query: torch.Tensor, w_candidate: torch.Tensor) -> torch.Tensor:
    """(B, W) circular correlation c[k] = Σ_j ⟨w_cand[:, j], w_query[:, j − k]⟩ (same as threedeg.model.yaw)."""
    n = w_query.shape[-1]
    fq = torch.fft.rfft(w_query, dim=-1)
    fc = torch.fft.rfft(w_candidate, dim=-1)
    return torch.fft.irfft((fc * torch.conj(fq)).sum(dim=1), n=n, dim=-1)
