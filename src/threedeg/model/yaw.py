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

from threedeg.geometry import yaw_of_rotation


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


# -- consensus over neighbouring places ---------------------------------------------------------------------
# One place's correlation answers from one 40 m submap; a half turn in a drift that looks alike from both ends
# within it is a near tie. The trajectory's neighbouring places (known poses, other crops) see the same
# query from a little further along: their correlations, turned into the place's frame by the known relative
# yaw and summed with a Gaussian weight in distance, break some of those ties and average the sub-column
# noise. The engine has it as an option (search.yaw_consensus_sigma_m; docs/tuning.md says what it measured).


@dataclass(frozen=True)
class PlaceNeighbours:
    """Each place's neighbours (itself included) as a sparse (N, N) matrix of weights exp(−d²/2σ²), and
    every place's heading yaw(T_p) in the map: neighbour j's correlation turns into p's frame by ψ_j − ψ_p
    (the yaw of T_p⁻¹ T_j for level poses; within a few hundredths of a degree on a 10° slope)."""

    weights: object  # scipy.sparse.csr_matrix (N, N), float64
    heading: np.ndarray  # (N,) float64, radians

    def of(self, place: int) -> np.ndarray:
        """Indices of the neighbours of one place."""
        w = self.weights
        return w.indices[w.indptr[place]:w.indptr[place + 1]]


def place_neighbours(poses: np.ndarray, sigma_m: float, max_dz_m: float = 3.0) -> PlaceNeighbours:
    """Neighbours within 3σ horizontally and max_dz_m vertically (another level of a mine is not one)."""
    from scipy.sparse import csr_matrix, identity
    from scipy.spatial import cKDTree

    poses = np.asarray(poses, dtype=np.float64)
    n = len(poses)
    xyz = poses[:, :3, 3]
    heading = yaw_of_rotation(poses[:, :3, :3])
    if sigma_m <= 0 or n == 0:
        return PlaceNeighbours(csr_matrix(identity(n, format="csr")), heading)
    pairs = cKDTree(xyz[:, :2]).query_pairs(3.0 * sigma_m, output_type="ndarray")
    pairs = pairs[np.abs(xyz[pairs[:, 0], 2] - xyz[pairs[:, 1], 2]) <= max_dz_m]
    d = np.linalg.norm(xyz[pairs[:, 0]] - xyz[pairs[:, 1]], axis=1)
    w = np.exp(-0.5 * (d / sigma_m) ** 2)
    rows = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(n)])
    cols = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(n)])
    return PlaceNeighbours(csr_matrix((np.concatenate([w, w, np.ones(n)]), (rows, cols)), shape=(n, n)), heading)


def _heading_ramp(heading: np.ndarray, n_freqs: int, sign: float) -> np.ndarray:
    """(K, F) phase e^{sign·i f ψ} of a turn by each heading ψ, for spectra of F frequencies."""
    freqs = np.arange(n_freqs, dtype=np.float64)
    return np.exp(sign * 1j * np.asarray(heading, np.float64)[:, None] * freqs[None, :])


def to_map_frame(f_places: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Place spectra (K, C, F) turned from each place's frame into the map's: × e^{+i f ψ} (complex64). Done
    once per database (or per place on demand), so that a query's consensus needs no per-neighbour phase."""
    ramp = _heading_ramp(heading, np.shape(f_places)[-1], +1.0).astype(np.complex64)
    return (np.asarray(f_places) * ramp[:, None, :]).astype(np.complex64, copy=False)


def consensus_correlation(f_query: np.ndarray, map_spectra, neighbours: PlaceNeighbours,
                          places: np.ndarray, cols: int) -> np.ndarray:
    """(K, W) correlation of the query against each of `places`, each the weighted mean of its neighbours'
    correlations turned into its frame. f_query (C, F) is the query's spectrum (``spectra``); map_spectra
    the places' spectra in the map frame (``to_map_frame``), (N, C, F), or a function of place indices giving
    theirs (a database too big to keep them).

    Place j's correlation peaks at the shift of δθ_j; in p's frame δθ_p = δθ_j + ψ_j − ψ_p, i.e. the shift
    k_p = k_j − s with s = (ψ_j − ψ_p)·W/2π, so c_p[k] = c_j[k + s]: a phase ramp e^{+2πi f s/W} on the
    cross-spectrum (exact for a fractional s, band-limited). Split as e^{+i f ψ_j} (each place into the map's
    frame, once, ``to_map_frame``) and e^{−i f ψ_p} (back into each place's), the sum is one sparse product."""
    places = np.asarray(places, dtype=np.int64).reshape(-1)
    sub = neighbours.weights[places]  # (K, N)
    unique = np.unique(sub.indices)
    f_map = map_spectra(unique) if callable(map_spectra) else np.asarray(map_spectra)[unique]
    cross = (f_map * np.conj(f_query)[None]).sum(axis=1)  # (U, F), once per place
    total = sub[:, unique] @ cross  # (K, F)
    total *= _heading_ramp(neighbours.heading[places], cross.shape[-1], -1.0)  # into each place's frame
    norm = np.asarray(sub.sum(axis=1)).reshape(-1)
    return np.fft.irfft(total, n=cols, axis=-1) / norm[:, None]
