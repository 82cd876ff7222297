"""Training in several processes (threedeg.train.launch, docs/design.md "Distributed training"): a 2-process gloo run
on CPU against a 1-process one, --resume under DDP, a failing process, bad --nproc and data before any process."""

import json
import os
import subprocess
import sys
import tempfile

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from threedeg.lidar import resolve_lidar  # noqa: E402
from threedeg.model.config import InputEncoding, ModelConfig, NetConfig, default_net_config, default_spec  # noqa: E402
from threedeg.model.export import load_model_folder, save_model  # noqa: E402
from threedeg.model.networks import ThreeDEG  # noqa: E402
from threedeg.model.runtime import DescriptorModel  # noqa: E402
from threedeg.train.command import run_training  # noqa: E402
from threedeg.train.data import load_sequence_images  # noqa: E402
from threedeg.train.loop import TrainConfig, TripletObjective  # noqa: E402
from threedeg.train.sampling import TripletPool, epoch_share  # noqa: E402
from threedeg.train.synthetic import make_synthetic_sequence  # noqa: E402

COLS = 90
# Two stage-1 epochs and one stage-2 epoch of 512 triplets: 8 steps of 32 per process and epoch in 2 processes.
SIZES = ["--epochs", "2", "--epochs-stage2", "1", "--triplets", "512", "--device", "cpu"]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return make_synthetic_sequence(tmp_path_factory.mktemp("seq") / "tunnel-a", seed=3, length=40.0)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A small untrained 3deg-eq model folder: `--init` gives the command its size (90 columns, 16 channels)."""
    base = default_net_config("3deg-eq")
    net = NetConfig(**{**base.__dict__, "conv_channels": (16, 16, 16), "fc_hidden": 64, "pools": ((2, 1),) * 3})
    lidar = resolve_lidar("vlp16")
    mcfg = ModelConfig(net, default_spec(lidar, COLS), lidar, InputEncoding(range_max_m=lidar.range_max_m))
    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("init") / "tiny"
    save_model(ThreeDEG(net, lidar.beams, COLS, lidar.range_max_m), mcfg, out)
    return out


def threedeg(tmp_path, *args):
    env = {**os.environ, "TMPDIR": str(tmp_path)}  # the launcher's logs and any crash file stay in the test's folder
    return subprocess.run([sys.executable, "-m", "threedeg.cli", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=300)


def stage1_loss(model_dir, images) -> float:
    """Place + yaw loss of a model on one fixed batch of 128 triplets."""
    model = load_model_folder(model_dir)[0].eval()
    pool = TripletPool([images])
    rng = np.random.default_rng(7)
    tb = pool.sample(rng, rng.integers(0, len(pool), 128), hard=False)
    t = [torch.from_numpy(np.ascontiguousarray(x)) for x in (tb.anchor, tb.positive, tb.negative, tb.delta_theta,
                                                             tb.anchor_label, tb.positive_label)]
    with torch.no_grad():
        return float(TripletObjective(model, TrainConfig())(*t, use_classifier=False)[0])


def model_files(folder):
    return sorted(p.name for p in folder.iterdir() if p.is_file())


def test_shares_of_an_epoch_are_disjoint_and_cover_it():
    shares = [epoch_share(101, seed=4, epoch=2, rank=r, world=3) for r in range(3)]
    assert sorted(np.concatenate(shares).tolist()) == list(range(101)) and {len(s) for s in shares} == {33, 34}
    assert not np.array_equal(shares[0], epoch_share(101, seed=4, epoch=3, rank=0, world=3))  # reshuffled
    assert np.array_equal(epoch_share(50, 4, 2, 0, 1), np.arange(50))  # one process: every slot, in order


def test_two_processes_train_a_model_like_one_process_and_resume(world, tiny, tmp_path):
    two, one = tmp_path / "two", tmp_path / "one"
    r = threedeg(tmp_path, "train", world, "--out", two, "--init", tiny, *SIZES, "--nproc", "2")
    assert r.returncode == 0, r.stderr
    assert sum(line.startswith("epoch 1/3 ") for line in r.stdout.splitlines()) == 1, r.stdout  # rank 0 speaks
    first = json.loads((two / "config.json").read_text())["training"]
    assert first["processes"] == 2 and [h["epoch"] for h in first["history"]] == [1, 2, 3]
    assert not list(tmp_path.glob("threedeg-train-*"))  # the logs go when the training succeeds

    cfg = TrainConfig(epochs=2, epochs_stage2=1, triplets_per_epoch=512, threads=1)
    run_training([world], one, init=str(tiny), config=cfg, device="cpu", progress=False, log=lambda s: None)
    images = load_sequence_images(world, default_spec("vlp16", COLS))
    before, after = stage1_loss(tiny, images), stage1_loss(two, images)
    assert after < 0.9 * before, (before, after)
    # The same model folder, ONNX graphs and outputs as from one process.
    assert model_files(two) == model_files(one)
    m2, m1 = DescriptorModel.load(two), DescriptorModel.load(one)
    import onnxruntime as ort

    for name in ("descriptor.onnx", "classifier.onnx"):
        s2, s1 = (ort.InferenceSession(str(f / name)) for f in (two, one))
        assert [(i.name, i.shape) for i in s2.get_inputs()] == [(i.name, i.shape) for i in s1.get_inputs()]
        assert [(o.name, o.shape) for o in s2.get_outputs()] == [(o.name, o.shape) for o in s1.get_outputs()]
    d2, d1 = m2.describe(images.scan_images[:5]), m1.describe(images.scan_images[:5])
    assert d2.q.shape == d1.q.shape == (5, 64) and d2.w.shape == d1.w.shape
    assert np.all(np.isfinite(d2.q)) and np.all(np.isfinite(d2.w))
    assert np.allclose(np.linalg.norm(d2.q, axis=1), 1.0, atol=1e-5)
    assert d2.class_probs.shape == d1.class_probs.shape == (5, 3)

    # --resume in two processes: one more stage-2 epoch on top of the checkpoint, the first three kept.
    r = threedeg(tmp_path, "train", world, "--out", two, "--init", tiny, *SIZES[:2], "--epochs-stage2", "2",
                 *SIZES[4:], "--nproc", "2", "--resume")
    assert r.returncode == 0, r.stderr
    assert "resumed at epoch 3 of 4" in r.stdout
    again = json.loads((two / "config.json").read_text())["training"]
    assert [h["epoch"] for h in again["history"]] == [1, 2, 3, 4] and again["history"][:3] == first["history"]


def test_a_failing_process_is_one_line(world, tiny, tmp_path):
    """A map that the checks before the start cannot see is broken (read by rank 0 when it cuts the images)."""
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(world, bad)
    (bad / "map.pcd").write_bytes((world / "map.pcd").read_bytes()[:300])
    r = threedeg(tmp_path, "train", bad, "--out", tmp_path / "m", "--init", tiny, *SIZES, "--nproc", "2")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "process 0 of 2 failed (exit 2)" in r.stderr and "map.pcd" in r.stderr and str(tmp_path) in r.stderr
    assert not (tmp_path / "m" / "config.json").exists()


def test_bad_nproc_and_missing_data_before_any_process(world, tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from threedeg.cli import app

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    cases = [(["--nproc", "0"], "--nproc"), (["--nproc", "-3"], "--nproc"), (["--nproc", "65"], "--nproc")]
    if torch.cuda.device_count() < 2:
        cases.append((["--nproc", "2", "--device", "cuda"], "CUDA"))
    for extra, word in cases:
        r = CliRunner().invoke(app, ["train", str(world), "--out", str(tmp_path / "m"), *extra])
        assert r.exit_code == 2 and len(r.stderr.strip().splitlines()) == 1 and word in r.stderr, (extra, r.stderr)
    r = CliRunner().invoke(app, ["train", str(tmp_path / "missing"), "--out", str(tmp_path / "m"), "--nproc", "2"])
    assert r.exit_code == 2 and len(r.stderr.strip().splitlines()) == 1 and "missing" in r.stderr, r.stderr
    assert not list(tmp_path.glob("threedeg-train-*"))  # no launcher was started


def test_gpu_recipe_checks_its_arguments_on_a_cpu_machine(world, tmp_path):
    """`recipe.py gpu` cannot run without CUDA here; its checks and its plan (--dry-run) can."""
    recipe = os.path.join(os.path.dirname(__file__), "..", "benchmarks", "recipe.py")
    data = tmp_path / "data"
    data.mkdir()
    (data / "tunnel-0").symlink_to(world)  # a folder of recipe.py's TRAIN_WORLDS

    def gpu(*args):
        return subprocess.run([sys.executable, recipe, "gpu", data, tmp_path / "out", *args], capture_output=True,
                              text=True, timeout=120)

    r = gpu("--nproc", "0")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--nproc" in r.stderr, r.stderr
    r = gpu("--nproc", "2", "--dry-run")
    plan = [json.loads(line) for line in r.stdout.splitlines()]
    assert r.returncode == 0 and plan[0]["step"] == "1-train" and len(plan) == 9, r.stderr
    # Batch 256 and 8 × the triplets of recipe.py's first step (4096 at batch 32), shared out among 2 processes.
    assert plan[0]["triplets_per_epoch"] == 8 * 4096 and plan[0]["steps_per_epoch_per_process"] == 64
    if torch.cuda.device_count() < 2:
        r = gpu("--nproc", "2")
        assert r.returncode == 2 and "CUDA" in r.stderr and not (tmp_path / "out").exists(), r.stderr
