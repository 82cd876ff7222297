import json

import numpy as np
import pytest

from threedeg.errors import InputError
from threedeg.lidar import PRESETS, LidarModel, resolve_lidar


def test_vlp16_preset_matches_data_sheet():
    m = resolve_lidar("vlp16")
    np.testing.assert_array_equal(m.beam_elevations_deg(), np.arange(-15, 16, 2))
    assert (m.columns, m.range_min_m, m.range_max_m) == (1800, 0.3, 100.0)


@pytest.mark.parametrize("name,beams",
                         [("hdl32e", 32), ("hdl64e", 64), ("os0-64", 64), ("os1-64", 64), ("os1-128", 128)])
def test_presets_have_their_beams_inside_the_fov(name, beams):
    m = resolve_lidar(name)
    e = m.beam_elevations_deg()
    assert len(e) == beams and e.min() >= m.fov_down_deg - 1e-9 and e.max() <= m.fov_up_deg + 1e-9
    assert np.all(np.diff(e) > 0)


def test_custom_model_from_json_and_yaml(tmp_path):
    d = {"name": "ouster-os0-64", "beams": 4, "elevations_deg": [-10, -3, 3, 10], "fov_down_deg": -11,
         "fov_up_deg": 11, "columns": 512, "range_min_m": 0.5, "range_max_m": 50}
    (tmp_path / "l.json").write_text(json.dumps(d))
    (tmp_path / "l.yaml").write_text("\n".join(f"{k}: {v}" for k, v in d.items()))
    for p in ("l.json", "l.yaml"):
        m = resolve_lidar(str(tmp_path / p))
        assert m.beams == 4 and m.columns == 512
        np.testing.assert_array_equal(m.beam_elevations_deg(), [-10, -3, 3, 10])
    uniform = LidarModel.from_dict({k: v for k, v in d.items() if k != "elevations_deg"})
    np.testing.assert_allclose(uniform.beam_elevations_deg(), np.linspace(-11, 11, 4))
    assert LidarModel.from_dict(resolve_lidar("os1-64").to_dict()) == PRESETS["os1-64"]


def test_bad_lidar_specs(tmp_path):
    with pytest.raises(InputError, match="unknown LiDAR"):
        resolve_lidar("nosuch")
    (tmp_path / "b.json").write_text('{"beams": 16}')
    with pytest.raises(InputError, match="missing field"):
        resolve_lidar(str(tmp_path / "b.json"))
    with pytest.raises(InputError, match="fov_up_deg must exceed"):
        LidarModel("x", 16, 10, -10, 100, 0.1, 10)


def test_beam_histogram_filters_match_scipy():
    """The LiDAR detector's smoothing and peak picking are in numpy (a cold locate imports no scipy): the same
    values as scipy.ndimage.gaussian_filter1d and the same peaks as scipy.signal.find_peaks(distance=...), on
    histograms with plateaus and on smoothed ones (no exact ties in height, where the order is scipy's own)."""
    from scipy.ndimage import gaussian_filter1d
    from scipy.signal import find_peaks

    from threedeg.io.lidar_detect import find_peaks_apart, smooth_gaussian

    rng = np.random.default_rng(0)
    for t in range(300):
        n = int(rng.integers(10, 400))
        counts = rng.poisson(rng.uniform(0.5, 30), n).astype(float)
        if t % 3 == 0:
            counts = np.round(counts / 5) * 5  # flat tops
        smooth = smooth_gaussian(counts, 2.0)
        assert np.allclose(smooth, gaussian_filter1d(counts, 2.0), atol=1e-9)
        x = smooth + rng.normal(0, 1e-6, n)
        distance = int(rng.integers(1, 12))
        assert np.array_equal(find_peaks_apart(x, distance), find_peaks(x, distance=distance)[0])
    plateau = np.array([0, 1, 3, 3, 3, 1, 0, 2, 2, 0], float)
    assert find_peaks_apart(plateau, 1).tolist() == find_peaks(plateau)[0].tolist() == [3, 7]
