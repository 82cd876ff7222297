"""The 3deg-eq descriptor graph as exported for speed (threedeg.model.export._EquivariantDescriptor) and
re-exporting a trained folder: same function as the training network, same shift invariance, in onnxruntime."""

import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from threedeg.errors import InputError  # noqa: E402
from threedeg.lidar import resolve_lidar  # noqa: E402
from threedeg.model.config import InputEncoding, ModelConfig, NetConfig, default_net_config, default_spec  # noqa: E402
from threedeg.model.export import reexport_descriptor, save_model  # noqa: E402
from threedeg.model.networks import ThreeDEG  # noqa: E402
from threedeg.model.runtime import DescriptorModel, sha256_file  # noqa: E402
from threedeg.partition import MapPartitioner  # noqa: E402
from threedeg.projection import project  # noqa: E402

LIDAR = resolve_lidar("vlp16")
SPEC = default_spec(LIDAR, 360)


def eq_net(padding: str = "circular", q_pool: str = "gem+spectrum") -> NetConfig:
    base = default_net_config("3deg-eq")
    return NetConfig(**{**base.__dict__, "conv_channels": (8, 8, 8), "fc_hidden": 32, "q_dim": 16, "w_dim": 8,
                        "cls_hidden": 16, "padding": padding, "q_pool": q_pool})


def corridor_images(n: int = 3) -> np.ndarray:
    """Range images of a synthetic corridor with a niche and a pillar, seen from n places along it."""
    rng = np.random.default_rng(0)
    xs = np.arange(-20, 20, 0.1)
    X, Z = np.meshgrid(xs, np.arange(0, 3, 0.1))
    walls = [np.column_stack([X.ravel(), np.full(X.size, y), Z.ravel()]) for y in (-2.0, 2.5)]
    niche = np.column_stack([np.full(300, 4.0), rng.uniform(2.5, 5.0, 300), rng.uniform(0, 3, 300)])
    pillar = np.column_stack([rng.uniform(-6.2, -5.8, 300), rng.uniform(-1.5, -1.1, 300), rng.uniform(0, 3, 300)])
    fx, fy = np.meshgrid(xs, np.arange(-2, 2.5, 0.1))
    floor = np.column_stack([fx.ravel(), fy.ravel(), np.zeros(fx.size)])
    part = MapPartitioner(np.vstack([*walls, niche, pillar, floor]).astype(np.float32), LIDAR)
    images = []
    for x in np.linspace(-3.0, 3.0, n):
        pose = np.eye(4)
        pose[:3, 3] = [x, 0.1, 1.0]
        images.append(project(part.submap(pose), SPEC))
    return np.stack(images)


def _saved(tmp_path, cfg: NetConfig, seed: int = 3):
    torch.manual_seed(seed)
    model = ThreeDEG(cfg, SPEC.rows, SPEC.cols).eval()
    config = save_model(model, ModelConfig(cfg, SPEC, LIDAR, InputEncoding()), tmp_path / "m")
    return model, config, DescriptorModel.load(tmp_path / "m")


@pytest.mark.parametrize("padding,q_pool", [("circular", "gem+spectrum"), ("circular", "gem"),
                                            ("zeros", "gem+spectrum")])
def test_fast_eq_graph_equals_the_training_network(tmp_path, padding, q_pool):
    model, config, rt = _saved(tmp_path, eq_net(padding, q_pool))
    assert config["onnx_max_abs_diff"]["descriptor.onnx"] <= 1e-4
    imgs = corridor_images()
    d = rt.describe(imgs)
    with torch.no_grad():
        q, w = model.descriptor(torch.from_numpy(imgs))
    assert np.max(np.abs(d.q - q.numpy())) <= 1e-5
    assert np.max(np.abs(d.w - w.numpy())) <= 1e-5
    # What makes it fast: no per-element Pow (scalar std::pow in onnxruntime), and with circular padding one
    # wrap-around of the input instead of a Slice/Concat pair before every conv.
    ops = [n.op_type for n in onnx.load(str(tmp_path / "m" / "descriptor.onnx")).graph.node]
    assert "Pow" not in ops and "Pad" not in ops
    assert ops.count("Concat") <= 3  # input wrap, the encoding's channel stack, GeM ⊕ spectrum


def test_fast_eq_graph_q_invariant_and_w_equivariant_to_column_shifts(tmp_path):
    _, _, rt = _saved(tmp_path, eq_net())
    img = corridor_images(1)[0]
    shifts = [1, 7, 90, 181, 359]
    d0 = rt.describe(img)
    d = rt.describe(np.stack([np.roll(img, k, axis=1) for k in shifts]))
    assert np.max(np.abs(d.q - d0.q)) < 1e-5
    for i, k in enumerate(shifts):
        assert np.max(np.abs(d.w[i] - np.roll(d0.w[0], k, axis=-1))) < 1e-5
    other = rt.describe(img[::-1].copy())  # ...and q still tells places apart
    assert np.max(np.abs(other.q - d0.q)) > 1e-3


def _old_graph_folder(tmp_path):
    """A folder as exported before the fast graph: descriptor.onnx traced straight from DescriptorNet."""
    import json
    import warnings

    from threedeg.model.export import _Descriptor, _random_images, write_manifest

    model, _, _ = _saved(tmp_path, eq_net())
    src = tmp_path / "m"
    imgs = _random_images(SPEC, 2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(_Descriptor(model.descriptor), (imgs,), str(src / "descriptor.onnx"),
                          input_names=["image"], output_names=["q", "w"],
                          dynamic_axes={"image": {0: "batch"}, "q": {0: "batch"}, "w": {0: "batch"}},
                          opset_version=17, dynamo=False)
    (src / "MODEL_CARD.md").write_text("# card\n")
    config = json.loads((src / "config.json").read_text())
    write_manifest(src, {k: v for k, v in config.items() if k != "files"})
    return src


def test_reexport_keeps_the_other_files_and_the_function(tmp_path):
    src = _old_graph_folder(tmp_path)
    old = DescriptorModel.load(src)
    assert "Pow" in [n.op_type for n in onnx.load(str(src / "descriptor.onnx")).graph.node]
    out = tmp_path / "fast"
    config = reexport_descriptor(src, out)
    fast = DescriptorModel.load(out)  # every hash in config.json matches
    assert "Pow" not in [n.op_type for n in onnx.load(str(out / "descriptor.onnx")).graph.node]
    assert sorted(config["files"]) == sorted(old.files)
    for name in ("classifier.onnx", "weights.safetensors", "MODEL_CARD.md"):
        assert sha256_file(out / name) == sha256_file(src / name)
    assert config["training"] == old.config["training"] and config["net"] == old.config["net"]
    imgs = corridor_images()
    a, b = old.describe(imgs), fast.describe(imgs)
    assert np.max(np.abs(a.q - b.q)) <= 1e-5 and np.max(np.abs(a.w - b.w)) <= 1e-5
    assert np.max(np.abs(a.class_probs - b.class_probs)) <= 1e-6
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp folder left behind


def test_reexport_refuses_a_folder_without_weights(tmp_path):
    _saved(tmp_path, eq_net())
    bad = tmp_path / "noweights"
    shutil.copytree(tmp_path / "m", bad)
    (bad / "weights.safetensors").unlink()
    with pytest.raises(InputError, match="weights.safetensors"):
        reexport_descriptor(bad, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_describe_many_equals_one_by_one(tmp_path):
    _, _, rt = _saved(tmp_path, eq_net())
    imgs = corridor_images(5)
    many = rt.describe(imgs)
    for i, img in enumerate(imgs):
        one = rt.describe(img)
        assert np.max(np.abs(one.q[0] - many.q[i])) <= 1e-6 and np.max(np.abs(one.w[0] - many.w[i])) <= 1e-6
        assert np.max(np.abs(one.class_probs[0] - many.class_probs[i])) <= 1e-6
    assert many.q.shape[0] == 5 and many.class_probs.shape == (5, 3)
