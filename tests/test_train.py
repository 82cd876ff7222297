"""Training: sampling, a few optimisation steps, yaw-augmented invariance, cmd_train, resume, bad input."""

import json
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from threedeg.errors import InputError  # noqa: E402
from threedeg.geometry import invert, wrap_angle, yaw_of  # noqa: E402
from threedeg.lidar import PRESETS, LidarModel  # noqa: E402
from threedeg.model.config import NetConfig, default_net_config, default_spec  # noqa: E402
from threedeg.model.losses import yaw_loss  # noqa: E402
from threedeg.model.networks import ThreeDEG  # noqa: E402
from threedeg.model.runtime import DescriptorModel  # noqa: E402
from threedeg.partition import PartitionConfig  # noqa: E402
from threedeg.train.command import cmd_train, run_training  # noqa: E402
from threedeg.train.data import check_lidar, load_sequence_images, open_training_sequence  # noqa: E402
from threedeg.train.loop import TrainConfig, TripletObjective, roll_range, train  # noqa: E402
from threedeg.train.sampling import TripletPool  # noqa: E402
from threedeg.train.synthetic import make_synthetic_sequence  # noqa: E402

COLS = 90


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("seq")
    return make_synthetic_sequence(root / "tunnel-a", seed=3, length=40.0)


@pytest.fixture(scope="module")
def images(world):
    return load_sequence_images(world, default_spec("vlp16", COLS))


def small(variant):
    base = default_net_config(variant)
    return NetConfig(**{**base.__dict__, "conv_channels": (16, 16, 16), "fc_hidden": 64,
                        "pools": ((2, 1),) * 3 if variant == "3deg-eq" else ((2, 2), (2, 2), (2, 2))})


def test_sampling_positives_near_negatives_far_and_yaw_target(images):
    pool = TripletPool([images])
    rng = np.random.default_rng(0)
    tb = pool.sample(rng, rng.integers(0, len(pool), 64), hard=True)
    assert tb.anchor.shape == (64, 16, COLS)
    # Undo the anchor's roll: the target then is the relative yaw of the poses plus the positive's roll.
    for k in range(len(pool))[:30]:
        a = pool.anchors[k]
        assert len(pool.pos_map[k]) + len(pool.pos_scan[k]) > 0
        for j in np.r_[pool.pos_map[k], pool.pos_scan[k]]:
            assert np.linalg.norm(pool.poses[j, :3, 3] - pool.poses[a, :3, 3]) <= 3.0
        for j in pool.hard[k]:
            assert 3.0 < np.linalg.norm(pool.poses[j, :3, 3] - pool.poses[a, :3, 3]) <= 6.0
    # Without augmentation δθ is the relative yaw T_positive_anchor.
    pool_plain = TripletPool([images], replace(pool.config, yaw_augment=False))
    rng = np.random.default_rng(1)
    slots = np.arange(10)
    tb = pool_plain.sample(rng, slots, hard=False)
    rng = np.random.default_rng(1)
    # Reproduce the positives drawn (same rng sequence) to check the target.
    for i, k in enumerate(slots):
        a = pool_plain.anchors[k]
        cands = np.r_[pool_plain.pos_map[k], pool_plain.pos_scan[k]]
        yaws = [wrap_angle(yaw_of(invert(pool_plain.poses[j]) @ pool_plain.poses[a])) for j in cands]
        assert np.min(np.abs(wrap_angle(np.array(yaws) - tb.delta_theta[i]))) < 1e-5
    assert np.any(pool.balanced_slots(np.random.default_rng(0), 50) >= 0)


def test_image_cache_is_keyed_by_the_partition(world, tmp_path):
    """Submaps cut with other settings are other images: they get their own cache file, not the old one."""
    spec = default_spec("vlp16", COLS)
    a = load_sequence_images(world, spec, tmp_path)
    b = load_sequence_images(world, spec, tmp_path, partition=PartitionConfig(radius_m=10.0))
    assert len(list(tmp_path.glob("*.npz"))) == 2
    assert b.map_images.max() <= 10.0 + 1e-3 < a.map_images.max()
    assert np.array_equal(load_sequence_images(world, spec, tmp_path).map_images, a.map_images)  # cached


def test_roll_curriculum_limits_the_rolls_and_keeps_the_yaw_target(images):
    pool = TripletPool([images])
    span = round(0.2 * COLS / 2)
    tb = pool.sample(np.random.default_rng(2), np.arange(min(40, len(pool))), hard=False, roll_max=0.2)
    assert np.all(np.abs(tb.anchor_shift) <= span) and np.any(tb.anchor_shift != 0)
    for i, k in enumerate(np.arange(min(40, len(pool)))):
        a = pool.anchors[k]
        cands = np.r_[pool.pos_map[k], pool.pos_scan[k]]
        rel = np.array([yaw_of(invert(pool.poses[j]) @ pool.poses[a]) for j in cands])
        # δθ = relative yaw + (k_a − k_p)·2π/W with both rolls within ±span.
        assert np.min(np.abs(wrap_angle(tb.delta_theta[i] - rel))) <= 2 * span * 2 * np.pi / COLS + 1e-5


def test_roll_range_schedule():
    cfg = TrainConfig(epochs=4, yaw_curriculum_start=0.1, yaw_curriculum_share=0.5)
    head = ThreeDEG(small("3deg"), 16, COLS)
    eq = ThreeDEG(small("3deg-eq"), 16, COLS)
    assert roll_range(head, cfg, 1, 0, 10) == pytest.approx(0.1)
    assert roll_range(head, cfg, 1, 10, 10) == pytest.approx(0.55)  # half way through the 20-step ramp
    assert roll_range(head, cfg, 1, 20, 10) == 1.0 and roll_range(head, cfg, 2, 0, 10) == 1.0
    assert roll_range(eq, cfg, 1, 0, 10) == 1.0  # the correlation needs no curriculum
    assert roll_range(head, replace(cfg, yaw_curriculum_start=1.0), 1, 0, 10) == 1.0  # the paper


def test_yaw_head_learns_with_the_roll_curriculum_not_without(images):
    """The paper's head on pairs of an image and a rolled copy (exact target): with rolls from the whole circle
    from the first step it stays at the (0, 0) saddle (loss 0.5, a guess); with the curriculum it learns."""
    imgs = images.scan_images[:8].astype(np.float32)
    fresh = np.random.default_rng(99)
    test_ka, test_kp = fresh.integers(0, COLS, 128), fresh.integers(0, COLS, 128)
    test_idx = fresh.integers(0, len(imgs), 128)
    steps, cfg = 250, TrainConfig(epochs=1, yaw_curriculum_start=0.1, yaw_curriculum_share=0.5)

    def pairs(idx, ka, kp):
        a = np.stack([np.roll(imgs[i], k, axis=1) for i, k in zip(idx, ka)])
        p = np.stack([np.roll(imgs[i], k, axis=1) for i, k in zip(idx, kp)])
        return torch.from_numpy(a), torch.from_numpy(p), torch.tensor((ka - kp) * 2 * np.pi / COLS).float()

    def trained_error(curriculum: bool) -> float:
        torch.manual_seed(0)
        model = ThreeDEG(small("3deg"), 16, COLS)
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        rng = np.random.default_rng(0)
        for step in range(steps):
            span = round(roll_range(model, cfg, 1, step, steps) * COLS / 2) if curriculum else COLS // 2
            a, p, delta = pairs(rng.integers(0, len(imgs), 32), rng.integers(-span, span + 1, 32),
                                rng.integers(-span, span + 1, 32))
            _, w = model.descriptor(torch.cat([a, p]))
            loss = yaw_loss(model.yaw_head(w[:32], w[32:]), delta)
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            a, p, delta = pairs(test_idx, test_ka, test_kp)
            out = model.yaw_head(model.descriptor(a)[1], model.descriptor(p)[1])
        est = torch.atan2(out[:, 1], out[:, 0])
        return float(np.degrees(np.abs(wrap_angle((est - delta).numpy())).mean()))

    with_curriculum, without = trained_error(True), trained_error(False)
    assert with_curriculum < 20.0 and without > 45.0, (with_curriculum, without)


@pytest.mark.parametrize("variant", ["3deg", "3deg-eq"])
def test_few_steps_lower_the_loss(images, variant):
    torch.manual_seed(0)
    model = ThreeDEG(small(variant), 16, COLS)
    obj = TripletObjective(model, TrainConfig())
    pool = TripletPool([images])
    tb = pool.sample(np.random.default_rng(0), np.arange(min(16, len(pool))), hard=False)
    t = lambda x: torch.from_numpy(np.ascontiguousarray(x))  # noqa: E731
    args = (t(tb.anchor), t(tb.positive), t(tb.negative), t(tb.delta_theta), t(tb.anchor_label),
            t(tb.positive_label), True)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = float(obj(*args)[0])
    for _ in range(15):
        loss, _ = obj(*args)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(obj(*args)[0]) < 0.8 * first


def test_yaw_augmented_training_makes_q_shift_tolerant(images):
    """3deg learns invariance from augmentation: q(image) and q(rolled image) get close (vs far places)."""
    torch.manual_seed(0)
    model = ThreeDEG(small("3deg"), 16, COLS)
    # Rolls from the whole circle from the first step (the paper's sampling): this is about augmentation
    # teaching q; the yaw head's roll curriculum (narrow rolls first) is tested on its own below.
    cfg = TrainConfig(epochs=12, epochs_stage2=0, triplets_per_epoch=384, batch=32, lr=1e-3, threads=1,
                      yaw_curriculum_start=1.0)

    def gap():
        model.eval()
        rng = np.random.default_rng(5)
        imgs = images.scan_images
        rolled = np.stack([np.roll(im, int(k), axis=1) for im, k in zip(imgs, rng.integers(10, 80, len(imgs)))])
        with torch.no_grad():
            q = model.descriptor(torch.from_numpy(imgs))[0].numpy()
            qr = model.descriptor(torch.from_numpy(rolled))[0].numpy()
        same = np.linalg.norm(q - qr, axis=1)
        xyz = images.scan_poses[:, :3, 3]
        far = np.linalg.norm(xyz[:, None] - xyz[None], axis=2) > 10.0
        other = np.linalg.norm(q[:, None] - qr[None], axis=2)[far]
        return float(np.median(same)), float(np.median(other))

    same0, other0 = gap()
    train(model, None, [images], [], cfg, device="cpu", progress=False, log=lambda s: None)
    same1, other1 = gap()
    # Untrained, q hardly depends on the image (ratio ≈ 1); trained, a rolled copy of a scan is clearly
    # nearer than scans of places over 10 m away.
    assert same0 / other0 > 0.9 and same1 / other1 < 0.7, (same0, other0, same1, other1)


def test_cmd_train_writes_a_loadable_model_and_resumes(world, tmp_path):
    out = tmp_path / "model"
    cfg = TrainConfig(epochs=1, epochs_stage2=1, triplets_per_epoch=64, batch=16, threads=1)
    r = run_training([world], out, "3deg-eq", val=[world], config=cfg, cols=COLS, progress=False,
                     log=lambda s: None)
    assert len(r["history"]) == 2 and "val" in r["history"][-1]
    m = DescriptorModel.load(out)
    assert m.variant == "3deg-eq" and m.spec.shape == (16, COLS) and m.has_classifier
    assert (out / "MODEL_CARD.md").exists() and (out / "checkpoint" / "state.safetensors").exists()
    d = m.describe(np.full((1, 16, COLS), 4.0, np.float32))
    assert d.class_probs.shape == (1, 3)
    # Resume: one more stage-2 epoch on top of the checkpoint.
    r2 = run_training([world], out, "3deg-eq", val=[], config=replace(cfg, epochs_stage2=2), cols=COLS,
                      resume=True, progress=False, log=lambda s: None)
    assert [h["epoch"] for h in r2["history"]] == [1, 2, 3]
    assert json.loads((out / "config.json").read_text())["training"]["history"][-1]["epoch"] == 3
    # Fine-tune from the written model folder, with holed anchors (threedeg.train.augment), as the shipped model.
    holed = replace(cfg, epochs_stage2=0, sampling=replace(cfg.sampling, no_return_prob=0.5))
    r3 = run_training([world], tmp_path / "tuned", "3deg-eq", init=str(out), config=holed,
                      progress=False, log=lambda s: None)
    assert len(r3["history"]) == 1 and DescriptorModel.load(tmp_path / "tuned").spec.shape == (16, COLS)
    assert "'no_return_prob': 0.5" in (tmp_path / "tuned" / "MODEL_CARD.md").read_text()  # the card's settings


def test_bad_input(tmp_path, world):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="scans"):
        cmd_train([empty], tmp_path / "m1")
    with pytest.raises(InputError):
        cmd_train([tmp_path / "missing"], tmp_path / "m1")
    # A sensor the model's image barely covers (+20°…+50°, the model's is ±16°) is refused; an HDL-32E is trained on.
    upward = LidarModel("upward", 16, 20.0, 50.0, 1800, 0.3, 100.0)
    other = make_synthetic_sequence(tmp_path / "up", seed=1, length=20.0, lidar=upward)
    with pytest.raises(InputError, match="covers only"):
        cmd_train([other], tmp_path / "m2", init="default")
    check_lidar(open_training_sequence(make_synthetic_sequence(tmp_path / "hdl", seed=1, length=20.0,
                                                               lidar="hdl32e")), PRESETS["vlp16"])
    incomplete = tmp_path / "incomplete"
    incomplete.mkdir()
    (incomplete / "config.json").write_text("{}")
    with pytest.raises(InputError, match="missing field"):
        cmd_train([world], tmp_path / "m3", init=str(incomplete))
    with pytest.raises(InputError, match="variant"):
        cmd_train([world], tmp_path / "m4", variant="nope")
    with pytest.raises(InputError, match="no-return-prob"):
        cmd_train([world], tmp_path / "m5", no_return_prob=1.5)


def test_cli_exit_code_2_for_bad_input(tmp_path):
    from typer.testing import CliRunner

    from threedeg.cli import app

    r = CliRunner().invoke(app, ["train", str(tmp_path), "--out", str(tmp_path / "m")])
    assert r.exit_code == 2
