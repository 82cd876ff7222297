"""Re-fit the classifier (q → straight / junction / turn) of a trained model on frozen descriptors.

The classifier is a small head on q (two FC layers; docs/design.md, "The equations"). In the full training it is
fitted in stage 2
for two short epochs beside the descriptor's own losses; on the shipped 3deg-eq model that left its macro
recall at 0.723 on the held-out worlds, with junction recall 0.41 and junction recall on the *training* worlds
as low as 0.13 (tunnel-0): the head was under-trained, not short of information in q. Here q is computed
once for every scan and map place with the exported descriptor (onnxruntime: exactly the q the engine
computes), and the head alone is trained on it for thousands of steps in seconds, with the paper's stage-2
recipe: class-balanced resampling, label smoothing and the multi-class hinge over the wrong classes
(threedeg.model.losses.multiclass_hinge_loss). Only classifier.onnx and the classifier's tensors in
weights.safetensors change; descriptor.onnx (and yaw_head.onnx) are copied byte for byte, so place
descriptors, and databases' places, stay the same.

    python benchmarks/recipe.py classifier DATA MODEL_DIR --out OUT_DIR
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from threedeg.errors import InputError
from threedeg.evaluate.metrics import classifier_recall, confusion
from threedeg.model.config import CLASSES
from threedeg.train.data import SequenceImages, check_lidar, load_sequence_images, open_training_sequence


@dataclass(frozen=True)
class ClassifierFitConfig:
    """Head training on frozen q. Defaults chosen by leave-one-training-world-out cross-validation
    (benchmarks/bench_classifier.py), never on the held-out worlds."""

    hidden: int = 64  # width of the first FC (the network's cls_hidden)
    steps: int = 2000
    batch: int = 96  # a third of each batch per class (class-balanced resampling)
    lr: float = 3e-3
    weight_decay: float = 0.0
    # On the hidden layer, training only (the exported graph has none). 0.3 by `bench_classifier.py --cv` on the q
    # of the model shipped on 13 Dec 18:40 (leave-one-world-out macro recall 0.822 vs 0.813 without; 0.5: 0.819).
    dropout: float = 0.3
    label_smoothing: float = 0.1
    use_map_places: bool = True  # train on the map's submaps too (labelled from map_labels.csv)
    # Copies of each training image turned by a random yaw (a column roll, exact for this projection), for
    # variants whose q is not yaw-invariant (3deg); None: 0 for 3deg-eq (q exactly invariant), else 4.
    yaw_rolls: int | None = None
    # Copies of each training image with blocks of no return (threedeg.train.augment), so that a hole in a scan
    # does not read as an opening. 1 by the frozen-q experiment quoted there (2 copies: 0.880 against 0.884).
    no_return_copies: int = 1
    # "class": a third of each batch per class; "world": the same, and within a class every training world
    # (sequence) equally often, so that a few large simulated worlds do not define the class; "world" by
    # `bench_classifier.py --cv` (docs/tuning.md, "classifier").
    balance: str = "world"
    seed: int = 0
    threads: int = 1

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class LabelledQ:
    """Descriptors and class indices (−1 unknown) of scans and places, with the sequence each comes from."""

    q: np.ndarray  # (N, Dq) float32
    labels: np.ndarray  # (N,) int64
    is_scan: np.ndarray  # (N,) bool
    sequence: np.ndarray  # (N,) int index into names
    names: list[str]
    probs: np.ndarray | None = None  # (N, 3) of the model's own classifier, when it has one

    def select(self, mask: np.ndarray) -> LabelledQ:
        return LabelledQ(self.q[mask], self.labels[mask], self.is_scan[mask], self.sequence[mask], self.names,
                         None if self.probs is None else self.probs[mask])

    def scans(self) -> LabelledQ:
        return self.select(self.is_scan)


def describe_sequences(model, seqs: Sequence[SequenceImages], yaw_rolls: int = 0, seed: int = 0,
                       no_return_copies: int = 0) -> LabelledQ:
    """q of every scan and map place of `seqs` through a runtime DescriptorModel (onnxruntime); with
    `yaw_rolls`, also of that many copies of each image rolled by a random number of columns (random yaw); with
    `no_return_copies`, of that many more with blocks of no return (rolled too when `yaw_rolls`)."""
    from threedeg.train.augment import punch_no_return

    rng = np.random.default_rng(seed)
    rolls, holed = max(0, int(yaw_rolls)), max(0, int(no_return_copies))
    qs, probs, labels, is_scan, seq_id = [], [], [], [], []
    for i, s in enumerate(seqs):
        for images, lab, scan in ((s.scan_images, s.scan_labels, True), (s.map_images, s.map_labels, False)):
            if len(images) == 0:
                continue
            for r in range(1 + rolls + holed):
                if r and rolls:
                    shifts = rng.integers(0, images.shape[-1], len(images))
                    images = np.stack([np.roll(im, int(k), axis=-1) for im, k in zip(images, shifts)])
                shown = np.stack([punch_no_return(im, rng) for im in images]) if r > rolls else images
                d = model.describe(shown)
                qs.append(d.q)
                probs.append(d.class_probs)
                labels.append(np.asarray(lab, np.int64))
                is_scan.append(np.full(len(images), scan))
                seq_id.append(np.full(len(images), i))
    if not qs:
        raise InputError("classifier: the sequences hold no images")
    return LabelledQ(np.concatenate(qs).astype(np.float32), np.concatenate(labels), np.concatenate(is_scan),
                     np.concatenate(seq_id), [s.name for s in seqs],
                     None if any(p is None for p in probs) else np.concatenate(probs))


def scores_summary(probs: np.ndarray, labels: np.ndarray) -> dict:
    """Macro recall, accuracy, per-class recall (by class name) and the confusion matrix."""
    r = classifier_recall(probs, labels, len(CLASSES))
    return {"macro_recall": r["classifier_recall"], "accuracy": r["classifier_accuracy"],
            "recall_per_class": {CLASSES[int(k)]: v for k, v in r["classifier_recall_per_class"].items()},
            "confusion": confusion(np.argmax(probs, axis=1), labels).tolist()}


def _balanced_draws(labels: np.ndarray, groups: np.ndarray | None, rng) -> Callable[[int], np.ndarray]:
    """A sampler of `n` indices: a class uniformly among those present, then (with `groups`) a group uniformly
    among those holding that class, then an item of that (group, class) cell, all with replacement."""
    keys = labels if groups is None else np.asarray(groups, np.int64) * len(CLASSES) + labels
    cells = [np.nonzero(keys == k)[0] for k in np.unique(keys)]
    cell_class = np.array([labels[ix[0]] for ix in cells])
    classes = np.unique(cell_class)
    order = np.argsort(cell_class, kind="stable")  # cells grouped by class
    per_class = np.array([np.sum(cell_class == c) for c in classes])
    first_cell = np.r_[0, np.cumsum(per_class)[:-1]]
    sizes = np.array([len(ix) for ix in cells])[order]
    starts = np.r_[0, np.cumsum(sizes)[:-1]]
    flat = np.concatenate([cells[k] for k in order])

    def draw(n: int) -> np.ndarray:
        cls = rng.integers(0, len(classes), n)
        cell = first_cell[cls]
        if groups is not None:  # without groups one cell per class, and the draws those of class balance alone
            cell = cell + rng.integers(0, 1 << 62, n) % per_class[cls]
        return flat[starts[cell] + rng.integers(0, 1 << 62, n) % sizes[cell]]

    return draw


def fit_classifier(classifier, q: np.ndarray, labels: np.ndarray, cfg: ClassifierFitConfig = ClassifierFitConfig(),
                   log: Callable[[str], None] | None = None, groups: np.ndarray | None = None) -> list[float]:
    """Train `classifier` (threedeg.model.networks.Classifier) in place on frozen q; returns the mean loss of
    each tenth of the steps. Each batch draws the same number of samples of every class present (with
    replacement), the paper's class-balanced resampling; with cfg.balance "world" and `groups` (the training
    world of each item), every world holding a class equally often within it. The loss is the label-smoothed
    multi-class hinge."""
    import torch
    from torch.nn import functional as F

    from threedeg.model.losses import multiclass_hinge_loss

    if cfg.balance not in ("class", "world"):
        raise InputError(f"classifier: balance must be 'class' or 'world', not {cfg.balance!r}")
    ok = labels >= 0
    q, labels = np.asarray(q, np.float32)[ok], np.asarray(labels, np.int64)[ok]
    if len(np.unique(labels)) < 2:
        raise InputError("classifier: the training data holds fewer than two classes")
    torch.set_num_threads(max(1, cfg.threads))
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    draw = _balanced_draws(labels, None if cfg.balance == "class" or groups is None else np.asarray(groups)[ok], rng)
    q_t, y_t = torch.from_numpy(q), torch.from_numpy(labels)
    opt = torch.optim.Adam(classifier.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    curve, chunk, acc = [], max(1, cfg.steps // 10), 0.0
    classifier.train()
    for step in range(cfg.steps):
        idx = draw(cfg.batch)
        h = F.relu(classifier.fc1(q_t[idx]))
        scores = classifier.fc2(F.dropout(h, cfg.dropout, training=True) if cfg.dropout > 0 else h)
        loss = multiclass_hinge_loss(scores, y_t[idx], cfg.label_smoothing)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        acc += float(loss.detach())
        if (step + 1) % chunk == 0:
            curve.append(acc / chunk)
            acc = 0.0
            if log is not None:
                log(f"classifier step {step + 1}/{cfg.steps} loss {curve[-1]:.4f}")
    classifier.eval()
    return curve


def fit_head(train: LabelledQ, cfg: ClassifierFitConfig = ClassifierFitConfig()):
    """(a new head for ``train``'s q, its loss curve): initialised from cfg.seed, cls_hidden = cfg.hidden, fitted
    on ``train`` (on its scans only without cfg.use_map_places)."""
    import torch

    from threedeg.model.config import NetConfig
    from threedeg.model.networks import Classifier

    fit_on = train if cfg.use_map_places else train.scans()
    torch.manual_seed(cfg.seed)
    head = Classifier(NetConfig(variant="3deg", q_dim=int(train.q.shape[1]), cls_hidden=int(cfg.hidden)))
    return head, fit_classifier(head, fit_on.q, fit_on.labels, cfg, groups=fit_on.sequence)


def classifier_probs(classifier, q: np.ndarray) -> np.ndarray:
    import torch

    with torch.no_grad():
        return torch.softmax(classifier(torch.from_numpy(np.asarray(q, np.float32))), dim=-1).numpy()


def _card_section(cfg: ClassifierFitConfig, train_names, val_names, before: dict | None, after: dict | None,
                  seconds: float, source: Path, rolls: int) -> str:
    lines = ["", "## Classifier re-fitted on frozen q (threedeg.train.classifier)", "",
             f"The descriptor is that of `{source.name}` (descriptor.onnx copied unchanged); the classifier was "
             f"trained again on its q of {len(train_names)} training worlds ({', '.join(train_names)}) for "
             f"{cfg.steps} steps in {seconds:.1f} s ({rolls} yaw-rolled copies per image): class-balanced "
             f"batches of {cfg.batch}" + (" (every world equally often within a class)" if cfg.balance == "world"
                                          else "")
             + f", label smoothing {cfg.label_smoothing}, multi-class hinge, Adam lr {cfg.lr}, "
             f"hidden {cfg.hidden}"
             + (", map places included" if cfg.use_map_places else "") + ".", ""]
    if after is not None:
        lines += [f"Held-out worlds ({', '.join(val_names)}), scans as recorded:", "",
                  "| | macro recall | straight | junction | turn |", "|---|---|---|---|---|"]
        for name, r in (("before", before), ("after", after)):
            if r is None:
                continue
            per = r["recall_per_class"]
            lines.append(f"| {name} | {r['macro_recall']:.3f} | "
                         + " | ".join(f"{per.get(c, float('nan')):.3f}" for c in CLASSES) + " |")
        lines += ["", "Confusion after (rows true, columns predicted; straight, junction, turn): "
                  + "; ".join(" ".join(str(x) for x in row) for row in after["confusion"]), ""]
    return "\n".join(lines) + "\n"


def _check_refit_inputs(rt, model_dir: Path, out: Path, train_dirs, val_dirs) -> None:
    """Bad input before any work: a model without a classifier or weights, a used --out, no or foreign data."""
    if rt.variant == "oreos":
        raise InputError(f"{model_dir}: variant 'oreos' has no classifier (use 3deg or 3deg-eq)")
    if "weights.safetensors" not in rt.files:
        raise InputError(f"{model_dir}: no weights.safetensors to update")
    if out.exists() and out.resolve() != model_dir.resolve() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"{out}: exists and is not empty; choose a new --out")
    if not train_dirs:
        raise InputError("classifier: give at least one training sequence folder")
    for d in list(train_dirs) + list(val_dirs):
        check_lidar(open_training_sequence(d), rt.lidar, f"the model in {model_dir}")


def _mark_card_refitted(card: str, before: dict | None, after: dict) -> str:
    """The model card with one line at its top saying the classifier was re-fitted and its new figure (the card's
    own classifier figures are the replaced head's). A shipped card opens with why it ships, a paragraph that
    paper_tables quotes: the line goes after that paragraph."""
    title, _, rest = card.partition("\n")
    was = "" if before is None else f" (was {before['macro_recall']:.3f})"
    line = (f"**Classifier re-fitted on frozen q**: held-out macro recall {after['macro_recall']:.3f}{was}; "
            "the figures below the settings are those of the original training, the last section those of "
            "the re-fit.\n")
    body = rest.lstrip("\n")
    if not body.startswith("**Why this model ships"):  # "**Why this model ships (date)**" too
        return f"{title}\n\n{line}{rest}"
    end = body.find("\n\n")
    first, tail = (body, "") if end < 0 else (body[:end], body[end + 2:])
    return f"{title}\n\n{first}\n\n{line}\n{tail}"


def _refitted_config(config: dict, net, onnx_diff: float, refit: dict) -> dict:
    """config.json of the re-fitted model (less its file hashes): the new head's sizes, its export check, and
    the re-fit recorded beside the original training."""
    config = {k: v for k, v in config.items() if k != "files"}
    config["net"] = net.to_dict()
    config["onnx_max_abs_diff"] = {**config.get("onnx_max_abs_diff", {}), "classifier.onnx": onnx_diff}
    training = dict(config.get("training", {}))
    training["classifier_refit"] = refit
    config["training"] = training
    return config


def refit_classifier(model_dir: Path, train_dirs: Sequence[Path], out: Path, val_dirs: Sequence[Path] = (),
                     cfg: ClassifierFitConfig = ClassifierFitConfig(), cache_dir: Path | None = None,
                     log: Callable[[str], None] = print) -> dict:
    """Write `out`: the model of `model_dir` with its classifier trained again on frozen q of `train_dirs`
    (validated on `val_dirs`' scans). `out` may be `model_dir` itself; it is replaced atomically. Returns
    {"before": …, "after": …, "loss_curve": […], "seconds": …} (before/after: held-out scores or None)."""
    from safetensors.torch import load_file, save_file

    from threedeg.io.outputs import staged_dir
    from threedeg.model.export import export_classifier_onnx, write_manifest
    from threedeg.model.runtime import DescriptorModel

    model_dir, out = Path(model_dir), Path(out)
    rt = DescriptorModel.load(model_dir)
    _check_refit_inputs(rt, model_dir, out, train_dirs, val_dirs)
    rt.set_threads(cfg.threads)
    t0 = time.perf_counter()
    rolls = cfg.yaw_rolls if cfg.yaw_rolls is not None else (0 if rt.variant == "3deg-eq" else 4)
    train_q = describe_sequences(rt, [load_sequence_images(d, rt.spec, cache_dir) for d in train_dirs], rolls,
                                 cfg.seed, cfg.no_return_copies)
    val_q = (describe_sequences(rt, [load_sequence_images(d, rt.spec, cache_dir) for d in val_dirs]).scans()
             if val_dirs else None)
    if val_q is not None and not np.any(val_q.labels >= 0):
        log("note: the held-out folders have no labels.csv: no held-out figure")
        val_q = None
    log(f"q of {len(train_q.q)} training items, {0 if val_q is None else len(val_q.q)} held-out scans "
        f"({time.perf_counter() - t0:.0f} s)")
    config = json.loads((model_dir / "config.json").read_text())
    from threedeg.model.config import NetConfig

    net = replace(NetConfig.from_dict(config["net"]), cls_hidden=int(cfg.hidden))
    before = scores_summary(val_q.probs, val_q.labels) if val_q is not None and val_q.probs is not None else None
    t1 = time.perf_counter()
    head, curve = fit_head(train_q, cfg)
    seconds = time.perf_counter() - t1
    after = scores_summary(classifier_probs(head, val_q.q), val_q.labels) if val_q is not None else None
    if after is not None:
        was = "–" if before is None else f"{before['macro_recall']:.3f}"
        log(f"held-out macro recall {was} → {after['macro_recall']:.3f} ({seconds:.1f} s of fitting)")

    in_place = out.exists() and out.resolve() == model_dir.resolve()
    with staged_dir(out, keep_subfolders=in_place) as tmp:  # in place, its checkpoints and caches are kept
        for name in rt.files:
            if name not in ("classifier.onnx", "weights.safetensors", "MODEL_CARD.md"):
                shutil.copy2(model_dir / name, tmp / name)
        state = {k: v for k, v in load_file(str(model_dir / "weights.safetensors")).items()
                 if not k.startswith("classifier.")}
        state.update({f"classifier.{k}": v.detach().contiguous() for k, v in head.state_dict().items()})
        save_file(state, str(tmp / "weights.safetensors"))
        diff = export_classifier_onnx(head, net.q_dim, tmp)
        card = (model_dir / "MODEL_CARD.md").read_text() if (model_dir / "MODEL_CARD.md").exists() else \
            f"# threedeg model — variant `{rt.variant}`\n"
        if after is not None:  # the card's own classifier figure is the replaced head's: say so at the top
            card = _mark_card_refitted(card, before, after)
        card += _card_section(cfg, train_q.names, [] if val_q is None else
                              [n for n in (Path(d).name for d in val_dirs)], before, after, seconds, model_dir, rolls)
        (tmp / "MODEL_CARD.md").write_text(card)
        refit = {"config": {**cfg.to_dict(), "yaw_rolls": rolls}, "train": train_q.names,
                 "val": [Path(d).name for d in val_dirs], "seconds": round(seconds, 2), "loss_curve": curve,
                 "before": before, "after": after}
        write_manifest(tmp, _refitted_config(config, net, diff, refit))
        DescriptorModel.load(tmp)  # the folder loads, hashes and all
        if val_q is not None:  # the exported head scores what the trained one did
            import onnxruntime as ort

            sess = ort.InferenceSession(str(tmp / "classifier.onnx"), providers=["CPUExecutionProvider"])
            if scores_summary(sess.run(["probs"], {"q": val_q.q})[0], val_q.labels)["confusion"] != after["confusion"]:
                raise RuntimeError("classifier.onnx does not reproduce the trained head's predictions")
    return {"before": before, "after": after, "loss_curve": curve, "seconds": seconds}
