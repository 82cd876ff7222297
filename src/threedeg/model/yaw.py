"""Yaw from per-column features by circular cross-correlation (the 3deg-eq variant; numpy only).

A yaw turn of the cloud by +α is a roll of the image columns by k = −α·W/2π (threedeg.projection), and
the equivariant network keeps that: w_place ≈ roll(w_query, k) along the last axis. The correlation
c[k] = Σ_j ⟨w_place[:, j], w_query[:, j − k]⟩ = IFFT(FFT(w_place) · conj(FFT(w_query)))[k]
peaks at that k, so δθ = −2πk/W (T_place_query ≈ R_z(δθ)). The peak is refined below one column by
a parabola through the peak and its two neighbours.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class YawEstimate:
    yaw_rad: np.ndarray  # (K,) δθ with T_place_query ≈ R_z(δθ)
    score: np.ndarray | None = None  # (K,) correlation peak height (cosine in [-1, 1]); higher is better
    second_yaw_rad: np.ndarray | None = None  # (K,) yaw of the second correlation peak
    second_score: np.ndarray | None = None  # (K,) its height


def circular_correlation(w_query: np.ndarray, w_candidates: np.ndarray) -> np.ndarray:
    """(K, W) correlation c[k] of each candidate with the query over column shifts k (see module doc).

    w_query (C, W); w_candidates (K, C, W). Both are expected normalised (‖w‖_F = 1), so c is a cosine.
    """
    wq = np.asarray(w_query, dtype=np.float32)
    wc = np.asarray(w_candidates, dtype=np.float32)
    if wc.ndim == wq.ndim:
        wc = wc[None]
    return correlation_from_spectra(spectra(wq), spectra(wc), wq.shape[-1])


def spectra(w: np.ndarray) -> np.ndarray:
    """FFT of per-column features along the columns (complex64): computed once per place, a database's
    spectra can be kept and reused by every query (``correlation_from_spectra``)."""
    return np.fft.rfft(np.asarray(w, dtype=np.float32), axis=-1)


def correlation_from_spectra(f_query: np.ndarray, f_candidates: np.ndarray, cols: int) -> np.ndarray:
    """``circular_correlation`` from spectra: f_query (C, F), f_candidates (K, C, F); cols W."""
    return np.fft.irfft((f_candidates * np.conj(f_query)[None]).sum(axis=1), n=cols, axis=-1)


def _parabolic_offset(c: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Sub-column offset in [−½, ½] of the peak at k from a parabola through c[k−1], c[k], c[k+1]."""
    n = c.shape[-1]
    rows = np.arange(len(k))
    left, mid, right = c[rows, (k - 1) % n], c[rows, k], c[rows, (k + 1) % n]
    denom = left - 2.0 * mid + right
    with np.errstate(invalid="ignore", divide="ignore"):
        off = np.where(denom < 0, 0.5 * (left - right) / denom, 0.0)
    return np.clip(np.nan_to_num(off), -0.5, 0.5)


def shift_to_yaw(shift: np.ndarray, cols: int) -> np.ndarray:
    """Column shift k (w_place = roll(w_query, k)) → δθ in [−π, π)."""
    return (-2.0 * np.pi * np.asarray(shift, dtype=float) / cols + np.pi) % (2.0 * np.pi) - np.pi


def yaw_from_correlation(corr: np.ndarray, exclude_deg: float = 30.0) -> YawEstimate:
    """Best and second-best peak of each row of a (K, W) correlation."""
    corr = np.asarray(corr, dtype=np.float64)
    k_count, n = corr.shape
    rows = np.arange(k_count)
    k1 = np.argmax(corr, axis=1)
    s1 = corr[rows, k1]
    # Second hypothesis: the best local maximum at least exclude_deg away from the first.
    local_max = (corr >= np.roll(corr, 1, axis=1)) & (corr >= np.roll(corr, -1, axis=1))
    dist = np.abs(((np.arange(n)[None, :] - k1[:, None]) + n // 2) % n - n // 2)
    masked = np.where(local_max & (dist >= exclude_deg / 360.0 * n), corr, -np.inf)
    k2 = np.argmax(masked, axis=1)
    s2 = masked[rows, k2]
    k2 = np.where(np.isfinite(s2), k2, k1)
    s2 = np.where(np.isfinite(s2), s2, s1)
    yaw1 = shift_to_yaw(k1 + _parabolic_offset(corr, k1), n)
    yaw2 = shift_to_yaw(k2 + _parabolic_offset(corr, k2), n)
    return YawEstimate(yaw1, s1.astype(float), yaw2, s2.astype(float))


def yaw_from_features(w_query: np.ndarray, w_candidates: np.ndarray) -> YawEstimate:
    return yaw_from_correlation(circular_correlation(w_query, w_candidates))


def yaw_from_head(cos_sin: np.ndarray) -> np.ndarray:
    """Decode the yaw head's (cos, sin) output: δθ = atan2(sin, cos)."""
    cs = np.asarray(cos_sin, dtype=np.float64).reshape(-1, 2)
    return np.arctan2(cs[:, 1], cs[:, 0])
