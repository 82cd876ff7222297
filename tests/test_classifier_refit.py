"""Classifier re-fit on frozen q (threedeg.train.classifier): place labels from map_labels.csv, the head's
training lowers its loss, the written model folder loads with only the classifier changed, bad input."""

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from threedeg.errors import InputError  # noqa: E402
from threedeg.model.config import CLASSES, default_spec  # noqa: E402
from threedeg.model.export import load_model_folder, write_manifest  # noqa: E402
from threedeg.model.losses import multiclass_hinge_loss  # noqa: E402
from threedeg.model.runtime import DescriptorModel, sha256_file  # noqa: E402
from threedeg.train.classifier import (  # noqa: E402
    ClassifierFitConfig,
    confusion,
    describe_sequences,
    fit_classifier,
    refit_classifier,
)
from threedeg.train.command import run_training  # noqa: E402
from threedeg.train.data import load_sequence_images, read_map_labels  # noqa: E402
from threedeg.train.loop import TrainConfig  # noqa: E402
from threedeg.train.synthetic import make_synthetic_sequence  # noqa: E402

COLS = 90
QUIET = {"log": lambda s: None}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("cls")
    seq = make_synthetic_sequence(root / "tunnel-c", seed=5, length=40.0)
    # Place labels of the map poses (as the simulator writes them): the label of the nearest scan, except
    # the first place, marked "turn" so that the file, not the nearest-scan rule, is seen to be used.
    imgs = load_sequence_images(seq, default_spec("vlp16", COLS))
    labels = [CLASSES[k] for k in imgs.map_labels]
    labels[0] = "turn" if labels[0] != "turn" else "straight"
    (seq / "map_labels.csv").write_text("place,label\n" + "".join(f"{i},{lab}\n" for i, lab in enumerate(labels)))
    return seq, labels


@pytest.fixture(scope="module")
def model_dir(world, tmp_path_factory):
    out = tmp_path_factory.mktemp("models") / "eq"
    cfg = TrainConfig(epochs=1, epochs_stage2=1, triplets_per_epoch=64, batch=16, threads=1)
    run_training([world[0]], out, "3deg-eq", config=cfg, cols=COLS, progress=False, **QUIET)
    return out


def test_map_labels_come_from_map_labels_csv_with_and_without_cache(world, tmp_path):
    seq, labels = world
    want = np.array([CLASSES.index(x) for x in labels])
    spec = default_spec("vlp16", COLS)
    assert np.array_equal(load_sequence_images(seq, spec).map_labels, want)
    cache = tmp_path / "cache"
    load_sequence_images(seq, spec, cache)  # writes the cache
    assert np.array_equal(load_sequence_images(seq, spec, cache).map_labels, want)  # read from it
    assert read_map_labels(tmp_path, 3) is None  # no file: None (nearest-scan rule)


def test_bad_map_labels_name_the_file(tmp_path):
    (tmp_path / "map_labels.csv").write_text("place,label\n0,straight\n1,crossroads\n")
    with pytest.raises(InputError, match=r"map_labels\.csv:3"):
        read_map_labels(tmp_path, 2)
    (tmp_path / "map_labels.csv").write_text("place,label\n0,straight\n")
    with pytest.raises(InputError, match="cover 1 places of the 2"):
        read_map_labels(tmp_path, 2)


def test_fit_lowers_the_hinge_loss_on_separable_q():
    # Three clusters on the unit sphere; the fitted head must separate them (a real optimisation, not a stub).
    from threedeg.model.config import NetConfig
    from threedeg.model.networks import Classifier

    rng = np.random.default_rng(0)
    centres = rng.normal(size=(3, 64))
    y = np.r_[np.zeros(200, int), np.ones(40, int), np.full(10, 2)]  # imbalanced, as in tunnels
    q = centres[y] + 0.5 * rng.normal(size=(len(y), 64))
    q = (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)
    torch.manual_seed(0)
    head = Classifier(NetConfig(variant="3deg"))
    with torch.no_grad():
        before = float(multiclass_hinge_loss(head(torch.from_numpy(q)), torch.from_numpy(y), 0.1))
    curve = fit_classifier(head, q, y, ClassifierFitConfig(steps=300))
    with torch.no_grad():
        scores = head(torch.from_numpy(q))
        after = float(multiclass_hinge_loss(scores, torch.from_numpy(y), 0.1))
    assert len(curve) == 10 and curve[-1] < curve[0]
    assert after < 0.5 * before, (before, after)
    m = confusion(scores.argmax(1).numpy(), y)
    assert np.all(np.diag(m) / m.sum(1) >= 0.9), m  # every class, the rare one too (balanced resampling)


def test_refit_writes_a_model_with_only_the_classifier_changed(world, model_dir, tmp_path):
    seq, _ = world
    out = tmp_path / "refit"
    cfg = ClassifierFitConfig(steps=400, hidden=32)
    r = refit_classifier(model_dir, [seq], out, [seq], cfg, **QUIET)
    m = DescriptorModel.load(out)
    assert m.has_classifier and m.variant == "3deg-eq"
    assert sha256_file(out / "descriptor.onnx") == sha256_file(model_dir / "descriptor.onnx")
    assert sha256_file(out / "classifier.onnx") != sha256_file(model_dir / "classifier.onnx")
    config = json.loads((out / "config.json").read_text())
    assert config["net"]["cls_hidden"] == 32
    assert config["training"]["classifier_refit"]["after"]["macro_recall"] == r["after"]["macro_recall"]
    assert "Classifier re-fitted" in (out / "MODEL_CARD.md").read_text()
    # The loss of the new head on the training q is lower than that of the head it replaces.
    src = DescriptorModel.load(model_dir)
    lq = describe_sequences(src, [load_sequence_images(seq, src.spec)])
    ok = lq.labels >= 0
    q, y = torch.from_numpy(lq.q[ok]), torch.from_numpy(lq.labels[ok])
    old, _, _ = load_model_folder(model_dir)
    new, _, _ = load_model_folder(out)
    with torch.no_grad():
        loss_old = float(multiclass_hinge_loss(old.classifier(q), y, cfg.label_smoothing))
        loss_new = float(multiclass_hinge_loss(new.classifier(q), y, cfg.label_smoothing))
        # The exported graph is the trained head: ONNX probabilities = softmax of the loaded weights' scores.
        probs = m.describe(load_sequence_images(seq, m.spec).scan_images[:8]).class_probs
        want = torch.softmax(new.classifier(torch.from_numpy(lq.q[:8])), -1).numpy()
    assert loss_new < loss_old, (loss_old, loss_new)
    assert np.allclose(probs, want, atol=1e-5)
    assert r["loss_curve"][-1] < r["loss_curve"][0]
    # In place: the same folder is replaced atomically and still loads.
    inplace = tmp_path / "inplace"
    shutil.copytree(model_dir, inplace)
    refit_classifier(inplace, [seq], inplace, (), replace(cfg, steps=50), **QUIET)
    assert DescriptorModel.load(inplace).has_classifier and (inplace / "checkpoint").is_dir()


def test_refit_bad_input(world, model_dir, tmp_path):
    seq, _ = world
    with pytest.raises(InputError, match="not a model folder"):
        refit_classifier(tmp_path / "nope", [seq], tmp_path / "o1", (), ClassifierFitConfig(steps=5), **QUIET)
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "x.txt").write_text("mine")
    with pytest.raises(InputError, match="not empty"):
        refit_classifier(model_dir, [seq], busy, (), ClassifierFitConfig(steps=5), **QUIET)
    assert (busy / "x.txt").read_text() == "mine"
    with pytest.raises(InputError, match="at least one"):
        refit_classifier(model_dir, [], tmp_path / "o2", (), ClassifierFitConfig(steps=5), **QUIET)
    assert not (tmp_path / "o2").exists()


def test_cli_train_classifier_only(world, model_dir, tmp_path):
    from typer.testing import CliRunner

    from threedeg.cli import app

    seq, _ = world
    out = tmp_path / "cli-refit"
    r = CliRunner().invoke(app, ["train", str(seq), "--out", str(out), "--init", str(model_dir), "--classifier-only",
                                 "--val", str(seq)])
    assert r.exit_code == 0, r.output
    assert "held-out macro recall" in r.output
    assert sha256_file(out / "descriptor.onnx") == sha256_file(model_dir / "descriptor.onnx")
    assert DescriptorModel.load(out).has_classifier
    # Without --init: one line, exit 2, nothing written.
    r = CliRunner().invoke(app, ["train", str(seq), "--out", str(tmp_path / "no"), "--classifier-only"])
    assert r.exit_code == 2 and "--init" in r.output and not (tmp_path / "no").exists()


def test_refit_with_unlabelled_val_and_unlabelled_train(world, model_dir, tmp_path):
    seq, _ = world
    bare = tmp_path / "bare"
    shutil.copytree(seq, bare)
    (bare / "labels.csv").unlink()
    (bare / "map_labels.csv").unlink()
    r = refit_classifier(model_dir, [seq], tmp_path / "o", [bare], ClassifierFitConfig(steps=20), **QUIET)
    assert r["after"] is None and DescriptorModel.load(tmp_path / "o").has_classifier
    with pytest.raises(InputError, match="fewer than two classes"):
        refit_classifier(model_dir, [bare], tmp_path / "o2", (), ClassifierFitConfig(steps=20), **QUIET)
    assert not (tmp_path / "o2").exists()


def test_refit_keeps_a_shipped_cards_why_block_first(world, model_dir, tmp_path):
    """paper_tables quotes a card's first paragraph: the re-fit's summary goes below a "Why this model ships"."""
    seq, _ = world
    src = tmp_path / "shipped"
    shutil.copytree(model_dir, src)
    card = (src / "MODEL_CARD.md").read_text()
    title, _, rest = card.partition("\n")
    # as the shipped card opens: the heading dated inside the bold
    why = "**Why this model ships (21 Dec)** — it measured best."
    (src / "MODEL_CARD.md").write_text(f"{title}\n\n{why}\n\n| a | b |\n{rest}")
    write_manifest(src, json.loads((src / "config.json").read_text()))
    refit_classifier(src, [seq], tmp_path / "out", [seq], ClassifierFitConfig(steps=50, hidden=16), **QUIET)
    paragraphs = (tmp_path / "out" / "MODEL_CARD.md").read_text().split("\n\n")
    assert paragraphs[1].startswith("**Why this model ships (21 Dec)**")
    assert paragraphs[2].startswith("**Classifier re-fitted on frozen q**") and paragraphs[3].startswith("| a | b |")


def test_describe_with_no_return_copies_adds_holed_copies(world, model_dir):
    # The classifier's data: q of every image, then of a copy with blocks of no return, same labels.
    seq, _ = world
    m = DescriptorModel.load(model_dir)
    imgs = load_sequence_images(seq, m.spec)
    plain = describe_sequences(m, [imgs])
    both = describe_sequences(m, [imgs], no_return_copies=1)
    n = len(plain.q)
    assert len(both.q) == 2 * n
    ns = len(imgs.scan_images)  # per kind (scans, then places): the originals first, then their holed copies
    assert np.allclose(both.q[:ns], plain.q[:ns], atol=1e-6)
    assert np.array_equal(both.labels[ns:2 * ns], both.labels[:ns])
    assert np.all(both.is_scan[:2 * ns]) and not np.any(both.is_scan[2 * ns:])
    moved = np.linalg.norm(both.q[ns:2 * ns] - both.q[:ns], axis=1)
    assert np.median(moved) > 1e-3  # the holes change q: they reached the network


def test_world_balance_draws_every_world_equally_within_a_class():
    # World 0 holds 900 straight and 90 junction items, world 1 holds 30 and 3, world 2 only 60 straight: under
    # "world" balance each class is still a third of the draws, and within a class each world holding it half
    # (junction) or a third (straight) of them, however few items it has. Without groups: class balance alone.
    from threedeg.train.classifier import _balanced_draws

    labels = np.r_[np.zeros(900, int), np.ones(90, int), np.zeros(30, int), np.ones(3, int), np.zeros(60, int)]
    groups = np.r_[np.zeros(990, int), np.ones(33, int), np.full(60, 2)]
    idx = _balanced_draws(labels, groups, np.random.default_rng(0))(60000)
    share = {c: np.mean(labels[idx] == c) for c in (0, 1)}
    assert abs(share[0] - 0.5) < 0.02 and abs(share[1] - 0.5) < 0.02, share
    for c, worlds in ((0, (0, 1, 2)), (1, (0, 1))):
        of_class = groups[idx][labels[idx] == c]
        for g in worlds:
            assert abs(np.mean(of_class == g) - 1 / len(worlds)) < 0.02, (c, g)
    plain = _balanced_draws(labels, None, np.random.default_rng(0))(60000)
    junction = groups[plain][labels[plain] == 1]
    assert abs(np.mean(junction == 1) - 3 / 93) < 0.01  # items in proportion within a class


def test_world_balance_fits_and_bad_balance_is_input_error():
    from threedeg.model.config import NetConfig
    from threedeg.model.networks import Classifier

    rng = np.random.default_rng(1)
    y = np.r_[np.zeros(300, int), np.ones(60, int), np.zeros(20, int), np.ones(20, int)]
    g = np.r_[np.zeros(360, int), np.ones(40, int)]
    q = (rng.normal(size=(3, 64))[y] + 0.5 * rng.normal(size=(len(y), 64))).astype(np.float32)
    head = Classifier(NetConfig(variant="3deg"))
    curve = fit_classifier(head, q, y, ClassifierFitConfig(steps=200, balance="world"), groups=g)
    assert curve[-1] < curve[0]
    with torch.no_grad():
        assert np.mean(head(torch.from_numpy(q)).argmax(1).numpy() == y) > 0.9
    with pytest.raises(InputError, match="balance"):
        fit_classifier(head, q, y, ClassifierFitConfig(steps=10, balance="sequence"), groups=g)
