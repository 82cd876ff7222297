"""Networks, losses, export and runtime of threedeg.model (tiny untrained networks; a few seconds)."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from threedeg.errors import InputError  # noqa: E402
from threedeg.lidar import resolve_lidar  # noqa: E402
from threedeg.model.config import InputEncoding, ModelConfig, NetConfig, default_net_config, default_spec  # noqa: E402
from threedeg.model.export import load_model_folder, save_model  # noqa: E402
from threedeg.model.losses import (  # noqa: E402
    correlation_yaw_loss,
    multiclass_hinge_loss,
    smooth_labels,
    triplet_loss,
    yaw_loss,
    yaw_to_shift,
)
from threedeg.model.networks import ThreeDEG, correlation_logits  # noqa: E402
from threedeg.model.runtime import DescriptorModel  # noqa: E402
from threedeg.model.yaw import (  # noqa: E402
    circular_correlation,
    consensus_correlation,
    place_neighbours,
    spectra,
    to_map_frame,
    yaw_from_correlation,
    yaw_from_features,
)
from threedeg.partition import MapPartitioner  # noqa: E402
from threedeg.projection import EMPTY, project  # noqa: E402

LIDAR = resolve_lidar("vlp16")


def tiny_net(variant: str) -> NetConfig:
    base = default_net_config(variant)
    return NetConfig(**{**base.__dict__, "conv_channels": (8, 8, 8), "fc_hidden": 32, "q_dim": 16,
                        "w_dim": 8 if variant == "3deg-eq" else 16, "yaw_hidden": 16, "cls_hidden": 16})


def tunnel_image(cols=360, seed=0):
    """Range image of a submap of a small synthetic corridor map (a box with a side niche and a pillar)."""
    rng = np.random.default_rng(seed)
    xs = np.arange(-20, 20, 0.1)
    zs = np.arange(0, 3, 0.1)
    X, Z = np.meshgrid(xs, zs)
    walls = [np.column_stack([X.ravel(), np.full(X.size, y), Z.ravel()]) for y in (-2.0, 2.5)]
    niche = np.column_stack([np.full(300, 4.0), rng.uniform(2.5, 5.0, 300), rng.uniform(0, 3, 300)])
    pillar = np.column_stack([rng.uniform(-6.2, -5.8, 300), rng.uniform(-1.5, -1.1, 300), rng.uniform(0, 3, 300)])
    fx, fy = np.meshgrid(xs, np.arange(-2, 2.5, 0.1))
    floor = np.column_stack([fx.ravel(), fy.ravel(), np.zeros(fx.size)])
    pts = np.vstack([*walls, niche, pillar, floor]).astype(np.float32)
    pose = np.eye(4)
    pose[:3, 3] = [0.3, 0.1, 1.0]
    local = MapPartitioner(pts, LIDAR).submap(pose)
    return project(local, default_spec(LIDAR, cols))


# -- losses on hand-made inputs -----------------------------------------------------------------------------
def test_triplet_loss_equals_formula_with_max():
    qa = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    qp = torch.tensor([[0.8, 0.6], [0.0, 1.0]])
    qn = torch.tensor([[0.0, 1.0], [0.0, -1.0]])
    # Row 0: d+ = 0.04 + 0.36 = 0.4, d− = 2, m = 0.5 → max(0, −1.1) = 0; row 1: d+ = 0, d− = 4 → 0.
    assert float(triplet_loss(qa, qp, qn, margin=0.5)) == pytest.approx(0.0)
    # Swapping positive and negative: row 0: 2 − 0.4 + 0.5 = 2.1; row 1: 4 − 0 + 0.5 = 4.5 → mean 3.3.
    assert float(triplet_loss(qa, qn, qp, margin=0.5)) == pytest.approx(3.3, abs=1e-6)
    assert float(triplet_loss(qa, qn, qp, margin=1.0)) == pytest.approx(3.8, abs=1e-6)


def test_yaw_loss_equals_formula():
    y = torch.tensor([[1.0, 0.0], [0.5, -0.5]])
    theta = torch.tensor([np.pi / 2, np.pi])
    expected = 0.5 * np.mean([(1 - 0) ** 2 + (0 - 1) ** 2, (0.5 + 1) ** 2 + (-0.5 - 0) ** 2])
    assert float(yaw_loss(y, theta)) == pytest.approx(expected, abs=1e-6)


def test_multiclass_hinge_equals_formula_with_label_smoothing():
    s = torch.tensor([[2.0, 0.5, 1.5]])
    lab = torch.tensor([0])
    # Plain: Σ_{j≠0} max(0, s_j − s_0 + 1) = max(0, −0.5) + max(0, 0.5) = 0.5.
    assert float(multiclass_hinge_loss(s, lab, 0.0)) == pytest.approx(0.5)
    a = 0.3
    y = np.array([1 - a + a / 3, a / 3, a / 3])
    h = [sum(max(0.0, float(s[0, j] - s[0, lab_]) + 1) for j in range(3) if j != lab_) for lab_ in range(3)]
    assert float(multiclass_hinge_loss(s, lab, a)) == pytest.approx(float(np.dot(y, h)), abs=1e-6)
    assert np.allclose(smooth_labels(lab, 3, a).numpy(), y[None])


def test_correlation_loss_lowest_at_true_shift_and_shift_convention():
    n = 36
    corr = torch.full((1, n), -1.0)
    corr[0, 5] = 1.0
    good = correlation_yaw_loss(corr, torch.tensor([5.0]))
    bad = correlation_yaw_loss(corr, torch.tensor([20.0]))
    assert float(good) < float(bad)
    # δθ = −2πk/W ↔ k: a +10° turn of the place relative to the query is a shift of −W/36 columns.
    assert float(yaw_to_shift(torch.tensor([np.radians(10.0)]), 360)) == pytest.approx(350.0, abs=1e-3)


# -- networks ------------------------------------------------------------------------------------------------
def test_encoding_keeps_empty_distinct_from_near():
    from threedeg.model.networks import EncodeRange

    enc = EncodeRange(100.0)(torch.tensor([[[EMPTY, 1e-3, 5.0]]]))
    assert enc.shape == (1, 2, 1, 3)
    assert enc[0, 1, 0, 0] == 0 and enc[0, 1, 0, 1] == 1  # the mask tells empty from near


@pytest.mark.parametrize("q_pool", ["gem", "gem+spectrum"])
def test_eq_q_exactly_invariant_to_any_column_shift_untrained(q_pool):
    torch.manual_seed(0)
    spec = default_spec(LIDAR, 360)
    cfg = NetConfig(**{**default_net_config("3deg-eq").__dict__, "q_pool": q_pool})
    net = ThreeDEG(cfg, spec.rows, spec.cols).eval()
    img = torch.from_numpy(tunnel_image())
    shifts = [1, 7, 90, 181, 359]
    with torch.no_grad():
        q0, w0 = net.descriptor(img[None])
        batch = torch.stack([torch.roll(img, k, dims=1) for k in shifts])
        q, w = net.descriptor(batch)
    assert torch.max(torch.abs(q - q0)) < 1e-5
    with torch.no_grad():  # ...while it does depend on the image: upside down is another place
        q_other = net.descriptor(torch.flip(img, dims=[0])[None])[0]
    assert torch.max(torch.abs(q_other - q0)) > 1e-3
    for i, k in enumerate(shifts):  # w is equivariant: rolled with the image
        assert torch.max(torch.abs(w[i] - torch.roll(w0[0], k, dims=-1))) < 1e-5


def test_eq_yaw_equals_applied_shift_within_one_column(tmp_path):
    torch.manual_seed(1)
    spec = default_spec(LIDAR, 360)
    net_cfg = default_net_config("3deg-eq")
    save_model(ThreeDEG(net_cfg, spec.rows, spec.cols), ModelConfig(net_cfg, spec, LIDAR), tmp_path / "m")
    m = DescriptorModel.load(tmp_path / "m")
    img = tunnel_image()
    shifts = np.array([0, 3, 45, -100, 170])
    d = m.describe(np.stack([img] + [np.roll(img, int(k), axis=1) for k in shifts]))
    est = m.yaw(d.w[0], d.w[1:])
    col = 2 * np.pi / spec.cols
    # The place image is the query rolled by k, so δθ = −2πk/W (threedeg.projection's convention).
    err = (est.yaw_rad - (-shifts * col) + np.pi) % (2 * np.pi) - np.pi
    assert np.all(np.abs(err) <= col), np.degrees(err)
    assert est.score is not None and np.all(est.score > 0.99)
    assert est.second_yaw_rad is not None and est.second_yaw_rad.shape == (len(shifts),)


def test_correlation_torch_matches_numpy_and_second_peak_for_symmetric_signal():
    rng = np.random.default_rng(0)
    wq = rng.normal(size=(4, 64)).astype(np.float32)
    wc = np.roll(wq, 9, axis=1)[None]
    c_np = circular_correlation(wq, wc)
    c_t = correlation_logits(torch.from_numpy(wq)[None], torch.from_numpy(wc)).numpy()
    assert np.allclose(c_np, c_t, atol=1e-4)
    assert int(np.argmax(c_np[0])) == 9
    # A signal with period W/2 (a symmetric corridor) has two equal peaks 180° apart.
    sym = np.tile(rng.normal(size=(4, 32)), (1, 2)).astype(np.float32)
    est = yaw_from_features(sym, np.roll(sym, 4, axis=1)[None])
    gap = abs(((est.yaw_rad - est.second_yaw_rad) + np.pi) % (2 * np.pi) - np.pi)
    assert gap[0] == pytest.approx(np.pi, abs=2 * np.pi / 64)
    assert est.second_score[0] == pytest.approx(est.score[0], rel=1e-4)
    # Sub-column refinement: a parabola-shaped peak between columns.
    k = np.arange(64)
    c = np.exp(-0.5 * ((k - 10.3) / 2.0) ** 2)[None]
    assert np.degrees(-yaw_from_correlation(c).yaw_rad[0]) * 64 / 360 == pytest.approx(10.3, abs=0.1)


def test_consensus_turns_neighbours_into_the_place_frame_and_breaks_a_half_turn_tie():
    """Places along a drift with other headings: the features each sees are the world's, rolled by its heading
    (a cloud turned by +α is a roll by −α·W/2π, so a sensor turned by ψ sees the world rolled by +ψ·W/2π).
    The middle place's own features are 180°-symmetric (a tie); its neighbours see the asymmetry."""
    from threedeg.geometry import yaw_pose

    cols, rng = 72, np.random.default_rng(3)
    world = rng.normal(size=(6, cols))
    symmetric = np.tile(world[:, : cols // 2], (1, 2))
    headings_deg = np.array([0.0, 30.0, 90.0, -45.0, 10.0])  # whole columns (5° each)
    xs = np.array([0.0, 1.0, 2.0, 3.0, 40.0])  # the last one too far to count
    poses = np.stack([yaw_pose(np.radians(h)) for h in headings_deg])
    poses[:, 0, 3] = xs

    def seen(feat, heading_deg):
        w = np.roll(feat, round(heading_deg / 5.0), axis=1)
        return (w / np.linalg.norm(w)).astype(np.float32)

    places = np.stack([seen(symmetric if i == 1 else world, h) for i, h in enumerate(headings_deg)])
    query_heading = 125.0
    fq = spectra(seen(world, query_heading))
    truth = np.radians(query_heading - headings_deg)  # δθ_p = yaw(T_p⁻¹ T_q)
    nb = place_neighbours(poses, sigma_m=1.0)
    assert list(nb.of(4)) == [4]  # 40 m away: alone
    assert set(nb.of(1)) == {0, 1, 2, 3}
    col = np.radians(5.0)
    for p in (0, 2, 3):
        est = yaw_from_correlation(consensus_correlation(fq, to_map_frame(spectra(places), nb.heading), nb,
                                                         np.array([p]), cols))
        assert abs((est.yaw_rad[0] - truth[p] + np.pi) % (2 * np.pi) - np.pi) <= col / 2
    own = yaw_from_features(seen(world, query_heading), places[1][None])
    assert own.second_score[0] == pytest.approx(own.score[0], rel=1e-4)  # the tie, alone
    # as a function of indices (a database too big to keep its spectra) and for several places at once
    def on_demand(ix):
        return to_map_frame(spectra(places[ix]), nb.heading[ix])

    est = yaw_from_correlation(consensus_correlation(fq, on_demand, nb, np.array([1, 4]), cols))
    err = (est.yaw_rad - truth[[1, 4]] + np.pi) % (2 * np.pi) - np.pi
    assert np.all(np.abs(err) <= col / 2), np.degrees(err)
    assert est.score[0] < 1.0 and est.score[1] == pytest.approx(1.0, abs=1e-4)


@pytest.mark.parametrize("variant", ["oreos", "3deg", "3deg-eq"])
def test_onnx_agrees_with_pytorch(tmp_path, variant):
    torch.manual_seed(2)
    spec = default_spec(LIDAR, 360)
    cfg = tiny_net(variant)
    model = ThreeDEG(cfg, spec.rows, spec.cols).eval()
    config = save_model(model, ModelConfig(cfg, spec, LIDAR, InputEncoding()), tmp_path / "m")
    assert all(d <= 1e-4 for d in config["onnx_max_abs_diff"].values())
    rt = DescriptorModel.load(tmp_path / "m")
    assert rt.variant == variant and rt.has_classifier == (variant != "oreos")
    imgs = np.stack([tunnel_image(seed=s) for s in range(3)])
    d = rt.describe(imgs)
    with torch.no_grad():
        q, w = model.descriptor(torch.from_numpy(imgs))
        assert np.max(np.abs(d.q - q.numpy())) <= 1e-4
        assert np.max(np.abs(d.w - w.numpy())) <= 1e-4
        if model.classifier is not None:
            p = torch.softmax(model.classifier(q), -1).numpy()
            assert np.max(np.abs(d.class_probs - p)) <= 1e-4
        if model.yaw_head is not None:
            cs = model.yaw_head(w[:1].repeat(3, 1), w).numpy()
            assert np.allclose(rt.yaw(d.w[0], d.w).yaw_rad, np.arctan2(cs[:, 1], cs[:, 0]), atol=1e-4)
    assert np.allclose(np.linalg.norm(d.q, axis=1), 1.0, atol=1e-5)
    # Fine-tuning reads back the same network from the folder.
    again, mcfg, _ = load_model_folder(tmp_path / "m")
    assert mcfg.variant == variant
    with torch.no_grad():
        assert torch.allclose(again.eval().descriptor(torch.from_numpy(imgs))[0], q, atol=1e-6)


# -- the model folder ----------------------------------------------------------------------------------------
def test_default_model_loads_without_torch():
    code = ("import sys, numpy as np\n"
            "from threedeg.model.runtime import DescriptorModel\n"
            "m = DescriptorModel.load(None)\n"
            "d = m.describe(np.full((2,) + m.spec.shape, 5.0, np.float32))\n"
            "e = m.yaw(d.w[0], d.w)\n"
            "assert d.q.shape[0] == 2 and e.yaw_rad.shape == (2,)\n"
            "assert 'torch' not in sys.modules, 'runtime imported torch'\n"
            "print(m.variant, m.lidar.name)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "vlp16" in r.stdout


def test_model_folder_refuses_tampered_incomplete_or_foreign(tmp_path):
    spec = default_spec(LIDAR, 360)
    cfg = tiny_net("3deg")
    save_model(ThreeDEG(cfg, spec.rows, spec.cols), ModelConfig(cfg, spec, LIDAR), tmp_path / "m")
    DescriptorModel.load(tmp_path / "m")
    bad = tmp_path / "tampered"
    shutil.copytree(tmp_path / "m", bad)
    data = bytearray((bad / "descriptor.onnx").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (bad / "descriptor.onnx").write_bytes(bytes(data))
    with pytest.raises(InputError, match="sha256"):
        DescriptorModel.load(bad)
    missing = tmp_path / "missing"
    shutil.copytree(tmp_path / "m", missing)
    (missing / "yaw_head.onnx").unlink()
    with pytest.raises(InputError, match="yaw_head.onnx"):
        DescriptorModel.load(missing)
    conf = tmp_path / "noconf"
    shutil.copytree(tmp_path / "m", conf)
    (conf / "config.json").unlink()
    with pytest.raises(InputError, match="config.json"):
        DescriptorModel.load(conf)
    version = tmp_path / "version"
    shutil.copytree(tmp_path / "m", version)
    c = json.loads((version / "config.json").read_text())
    c["format_version"] = 99
    (version / "config.json").write_text(json.dumps(c))
    with pytest.raises(InputError, match="version"):
        DescriptorModel.load(version)
    with pytest.raises(InputError):
        DescriptorModel.load(tmp_path / "nothing-here")
    m = DescriptorModel.load(tmp_path / "m")
    assert m.matches_lidar(LIDAR) and not m.matches_lidar(resolve_lidar("hdl32e"))
