"""The recipe of the shipped default model: which simulated worlds train it, which check it.

    python benchmarks/recipe.py data DATA_DIR          # simulate the worlds (skips existing folders)
    python benchmarks/recipe.py train DATA_DIR OUT --variant 3deg-eq   # then re-fits its classifier
    python benchmarks/recipe.py classifier DATA_DIR MODEL_DIR --out OUT   # re-fit the classifier alone
    python benchmarks/recipe.py finetune DATA_DIR MODEL_DIR OUT   # stage 2 again from a model, then re-fit
        # (--epochs N first continues stage 1 from the model: hard negatives, lr --lr, new triplets by --seed)
    python benchmarks/recipe.py ship MODEL_DIR --why WHY.md   # make a trained model the package's default
    python benchmarks/recipe.py gpu DATA_DIR OUT --nproc N   # all the shipped model's steps on N CUDA GPUs, bf16
        # (benchmarks/recipe_gpu.py; never run yet, it needs a GPU: --dry-run checks and prints the plan anywhere)

DATA_DIR receives the simulated sequence folders. The meshes, point maps and cave tiles some worlds are made from
are read from the shared data folder: `--data-root DIR`, else $THREEDEG_DATA, else ../shared/data beside the
checkout (threedeg.sim.data_root). A developer's script, not a `threedeg` command: it needs that shared data,
which users do not have, and `ship` writes into the package; `threedeg train` is the users' training command.

The shipped model is, in order: `train --variant 3deg-eq --epochs 8 --epochs-stage2 3 --triplets 4096` (21 min of
epochs on 2 cores); `finetune` of that (5 stage-2 epochs at lr 1e-4); `finetune --epochs 10 --epochs-stage2 0
--lr 3e-4 --triplets 4096 --seed 1` (10 more stage-1 epochs, 46 min on one thread; call it EQ_CONT); then, with
the descriptor trained on CLASSIFIER_WORLDS too (`--with-classifier-worlds`), from EQ_CONT `finetune
--epochs-stage2 5 --triplets 2048 --seed 2`, `finetune --epochs-stage2 5 --triplets 2048 --seed 3` and `finetune
--epochs 6 --epochs-stage2 4 --lr 3e-4 --triplets 4096 --seed 5` (41 min; shipped 13 Dec); then, with the four
`winding` worlds added to CLASSIFIER_WORLDS, `finetune --epochs 4 --epochs-stage2 4 --lr 3e-4 --triplets 4096
--seed 8 --with-classifier-worlds` (30 min) and `finetune --epochs-stage2 5 --triplets 2048 --seed 10
--no-return-prob 0.5 --with-classifier-worlds` (9 min; anchors holed with blocks of no return, threedeg.train.augment);
then, with STYLED_WORLDS simulated (maps made as other tools make them, scans of four sensors off the route),
`finetune --epochs 4 --epochs-stage2 3 --lr 3e-4 --triplets 4096 --seed 12 --no-return-prob 0.5
--with-styled-worlds` (TRAIN_WORLDS and STYLED_WORLDS; 21 min of epochs on 2 shared cores; shipped 21 Dec).
Each finetune ends by re-fitting the classifier (since 14 Dec with one holed copy of each image); the card says why
it ships.
The paper's networks for comparison: `train --variant 3deg --epochs 10 --epochs-stage2 3 --triplets 8192
--oreos-out OREOS_DIR` (75 min on one thread; its yaw head needs the roll curriculum of threedeg.train.loop, on
by default), then for 3deg `finetune --epochs-stage2 10 --triplets 2048 --seed 2 --with-classifier-worlds`
(11 min; classifier 0.831 → 0.871 at a random yaw). Image caches (--cache) are keyed by the partition settings
(threedeg.train.data.CACHE_VERSION), so the network sees the submaps the database will cut.

Validation worlds are never trained on: other seeds of the procedural presets (new layouts) and a real
mine mesh (GM-KUM) that no training world comes from.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

TRAIN_WORLDS: list[tuple[str, str, int]] = [  # (folder name, world, seed)
    ("tunnel-0", "tunnel", 0),
    ("mine-0", "mine", 0),
    ("corridor-0", "corridor", 0),
    ("tiny-tunnel-0", "tiny-tunnel", 0),
    ("tiny-tunnel-1", "tiny-tunnel", 1),
    ("t-junction-0", "t-junction", 0),
    ("t-junction-1", "t-junction", 1),
    # Not the room-and-pillar mine (pittsburgh): benchmarks/bench_aliasing.py measures false accepts on it as a
    # world the model has never seen, and the shipped model was trained without it.
]
# A world is a preset name or a path inside the shared data folder (threedeg.sim.data_root).
VAL_WORLDS: list[tuple[str, str, int]] = [
    ("val-tunnel-5", "tunnel", 5),
    ("val-mine-5", "mine", 5),
    ("val-tiny-tunnel-9", "tiny-tunnel", 9),
    ("val-gm-kum-0", "mines/gm-kum/GM-KUM.stl", 0),
]
# Blind worlds: never trained on, and their misses not studied (GM-KUM's were, to find the no-return augmentation,
# so it stopped being blind then). benchmarks/bench_learning.py scores them apart, not pooled with VAL_WORLDS.
# Jinchuan is a scanned point map (a surface splatted from its points); an earlier experiment tried it as classifier
# data and left it out (the comment below CLASSIFIER_WORLDS).
# Its foreign-map worlds (benchmarks/bench_foreign.py) were opened for study on 21 Dec; no training uses it.
BLIND_WORLDS: list[tuple[str, str, int]] = [
    ("blind-jinchuan-0", "mines/jinchuan/2025-04-21-11-04-46.pcd", 0),
]
# Extra worlds for the classifier re-fit (threedeg.train.classifier) and, with `finetune --with-classifier-worlds`,
# for the descriptor too (the shipped model's last steps), as (name, world, seed, scale, up axis):
# worlds composed of the DARPA SubT cave tiles (real rock surfaces, junction/turn geometry; the tiles' scale and
# Y-up axes from the shared data folder's README.md). On the frozen q of the shipped 3deg-eq model they raised
# held-out macro recall from 0.840 ± 0.014 to 0.882 ± 0.005 (3 seeds; GM-KUM 0.54 → 0.64),
# benchmarks/bench_classifier.py.
CLASSIFIER_WORLDS: list[tuple[str, str, int, float | None, str | None]] = [
    ("cave-a-0", "tiles/subt-cave/type_a", 0, 0.191, "y"),
    ("cave-b-0", "tiles/subt-cave/type_b", 0, 0.311, "y"),
    ("cave-a-1", "tiles/subt-cave/type_a", 1, 0.191, "y"),
    # More layouts of the same sources (new seeds), for the classifier only: scored on the same ten leave-one-world-
    # out folds (the worlds above and TRAIN_WORLDS, each left out in turn, held-out worlds untouched), the shipped
    # model's re-fit went from CV macro recall 0.820 to 0.843 with seven of them (cave-a-2, cave-b-1, tunnel-1,
    # mine-1, corridor-1, tiny-tunnel-2, t-junction-2) and 0.846 with all thirteen.
    ("cave-a-2", "tiles/subt-cave/type_a", 2, 0.191, "y"),
    ("cave-a-3", "tiles/subt-cave/type_a", 3, 0.191, "y"),
    ("cave-b-1", "tiles/subt-cave/type_b", 1, 0.311, "y"),
    ("cave-b-2", "tiles/subt-cave/type_b", 2, 0.311, "y"),
    ("tunnel-1", "tunnel", 1, None, None),
    ("tunnel-2", "tunnel", 2, None, None),
    ("mine-1", "mine", 1, None, None),
    ("mine-2", "mine", 2, None, None),
    ("mine-3", "mine", 3, None, None),
    ("corridor-1", "corridor", 1, None, None),
    ("tiny-tunnel-2", "tiny-tunnel", 2, None, None),
    ("t-junction-2", "t-junction", 2, None, None),
    ("t-junction-3", "t-junction", 3, None, None),
    # Bends cut wide and passing bays (the `winding` preset): wide places that are not junctions. Added with the
    # no-return augmentation (threedeg.train.augment). Held-out macro recall of heads on frozen q (3 seeds): the model
    # shipped on 13 Dec 0.849, with them in the head's data 0.844, with holed copies instead 0.862; a model fine-tuned
    # with them (5 stage-2 epochs) 0.850, with holed copies too 0.884. The trained figures are in the model card.
    ("winding-0", "winding", 0, None, None),
    ("winding-1", "winding", 1, None, None),
    ("winding-2", "winding", 2, None, None),
    ("winding-3", "winding", 3, None, None),
    # Junctions whose side arms are short dead-end crosscuts (the `crosscuts` preset), as on the real meshes where the
    # classifier missed junctions (docs/tuning.md, "classifier"; bench_classifier_worlds.py).
    ("crosscuts-0", "crosscuts", 0, None, None),
    ("crosscuts-1", "crosscuts", 1, None, None),
    ("crosscuts-2", "crosscuts", 2, None, None),
    ("crosscuts-3", "crosscuts", 3, None, None),
    ("crosscuts-4", "crosscuts", 4, None, None),
    ("crosscuts-5", "crosscuts", 5, None, None),
]
# Left out of the classifier's data, measured (added to the above, same benchmark): pittsburgh-0 (room and pillar,
# 4-way junctions on a grid) lowered held-out macro recall 0.882 → 0.866, jinchuan (a scanned point map) → 0.859.
CLASSIFIER_SKIP = ("pittsburgh-0",)


# Worlds whose maps are made the way other tools make them (threedeg.sim.map_styles) and whose scans come from
# other sensors and platforms, off the mapping route at random yaw: so that the descriptor learns to match a live
# scan against a drifted, blurred or voxel-centroid map. Seeds 10–29 are new layouts, used nowhere else; none is a
# world of benchmarks/bench_foreign.py (its seeds are 31–48) nor a validation world.
# (folder name, world, seed, scale, up axis, map style, LiDAR, platform, query offset m, place spacing m)
STYLED_WORLDS: list[tuple] = [
    ("tunnel-slam-10", "tunnel", 10, None, None, {"name": "slam", "ghosts_per_100m": 2.0, "unmapped_per_100m": 1.0},
     "vlp16", "ground", 3.0, 1.0),
    ("mine-slam-11", "mine", 11, None, None, {"name": "slam", "ghosts_per_100m": 1.0}, "hdl32e", "ground", 3.0, 2.0),
    ("corridor-voxel-12", "corridor", 12, None, None, {"name": "voxel-centroid", "voxel_m": 0.1}, "os1-128",
     "ground", 2.0, 1.0),
    ("t-junction-slam-13", "t-junction", 13, None, None, {"name": "slam", "unmapped_per_100m": 1.0}, "vlp16",
     "ground", 2.0, 1.0),
    ("winding-slam-14", "winding", 14, None, None, {"name": "slam", "voxel_m": 0.1}, "os0-64", "aerial", 2.0, 2.0),
    ("tiny-tunnel-voxel-15", "tiny-tunnel", 15, None, None, {"name": "voxel-centroid", "voxel_m": 0.25}, "vlp16",
     "ground", 3.0, 1.0),
]


# Query scans per styled world: enough anchors for training; the simulator's default (2 per metre of route) made
# a 1 km mine with a 32-beam sensor a quarter of an hour of ray casting.
STYLED_QUERIES = 400


def simulate_styled(data: Path, worlds=STYLED_WORLDS, log=print, data_root: Path | None = None) -> list[Path]:
    """Simulate each styled world into data/<name> (folders already there are kept; missing sources skipped)."""
    from threedeg.sim.map_styles import resolve_map_style

    out = []
    for name, world, seed, scale, up_axis, style, lidar, platform, offset, spacing in worlds:
        kw = dict(style)
        folder = _simulate_one(data / name, world, data_root, log, seed=seed, scale=scale, up_axis=up_axis,
                               lidar=lidar, platform=platform, spacing=spacing, query_offset_m=offset,
                               queries=STYLED_QUERIES, map_style=resolve_map_style(kw.pop("name"), **kw))
        out += [folder] if folder is not None else []
    return out


def classifier_train_dirs(data: Path) -> list[Path]:
    """The folders the classifier re-fit trains on: the descriptor's training worlds, CLASSIFIER_WORLDS and
    STYLED_WORLDS (those simulated)."""
    names = [n for n, *_ in TRAIN_WORLDS if n not in CLASSIFIER_SKIP] + [n for n, *_ in CLASSIFIER_WORLDS] + \
        [n for n, *_ in STYLED_WORLDS]
    return [data / n for n in names if (data / n / "meta.json").exists()]


def simulate_all(data: Path, worlds, log=print, data_root: Path | None = None) -> list[Path]:
    """Simulate each world into data/<name> (folders already there are kept); worlds whose source file is
    missing from the shared data folder are skipped with a line."""
    out = []
    for name, world, seed, *mesh in worlds:
        scale, up_axis = mesh if mesh else (None, None)
        folder = _simulate_one(data / name, world, data_root, log, seed=seed, scale=scale, up_axis=up_axis)
        out += [folder] if folder is not None else []
    return out


def _simulate_one(folder: Path, world: str, data_root: Path | None, log, **options) -> Path | None:
    """One world simulated into ``folder`` unless it is there already; None (with a line) when it cannot be."""
    from threedeg.errors import InputError
    from threedeg.sim import WORLD_PRESETS, shared_world, simulate_sequence

    if (folder / "meta.json").exists():
        return folder
    source = shared_world(world, data_root)
    if world not in WORLD_PRESETS and not Path(source).exists():
        log(f"skip {folder.name}: {source} not found (--data-root or $THREEDEG_DATA)")
        return None
    t0 = time.perf_counter()
    try:
        simulate_sequence(source, folder, **options)
    except InputError as exc:  # a world the simulator cannot use (yet): leave it out, say so
        log(f"skip {folder.name}: {exc}")
        return None
    log(f"{folder.name}: {time.perf_counter() - t0:.0f} s")
    return folder


def ship(model_dir: Path, why: str) -> Path:
    """Copy the model files (not checkpoints) into threedeg/data/models/default with `why` at the top of
    its card, re-hash, and check that the runtime loads it."""
    import json
    import shutil

    from threedeg.io.outputs import staged_dir
    from threedeg.model.export import write_manifest
    from threedeg.model.runtime import DEFAULT_MODEL_DIR, DescriptorModel

    DescriptorModel.load(model_dir)  # refuse a broken source
    with staged_dir(DEFAULT_MODEL_DIR) as tmp:
        for f in model_dir.iterdir():
            if f.is_file() and f.name not in ("config.json", "MODEL_CARD.md"):
                shutil.copy2(f, tmp / f.name)
        card = (model_dir / "MODEL_CARD.md").read_text()
        title, _, rest = card.partition("\n")
        (tmp / "MODEL_CARD.md").write_text(f"{title}\n\n{why.strip()}\n{rest}")
        write_manifest(tmp, json.loads((model_dir / "config.json").read_text()))
        DescriptorModel.load(tmp)
    return DEFAULT_MODEL_DIR


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("data")
    d.add_argument("data", type=Path)
    d.add_argument("--data-root", type=Path, default=None,
                   help="shared meshes, point maps and tiles (default: $THREEDEG_DATA, else ../shared/data)")
    t = sub.add_parser("train")
    t.add_argument("data", type=Path)
    t.add_argument("out", type=Path)
    t.add_argument("--variant", default="3deg-eq")
    t.add_argument("--epochs", type=int, default=None)
    t.add_argument("--epochs-stage2", type=int, default=None)
    t.add_argument("--triplets", type=int, default=None)
    t.add_argument("--yaw-weight", type=float, default=None)
    t.add_argument("--threads", type=int, default=None)
    t.add_argument("--note", default="")
    t.add_argument("--resume", action="store_true")
    t.add_argument("--oreos-out", type=Path, default=None, help="3deg: also export its stage 1 as oreos here")
    t.add_argument("--cache", type=Path, default=None, help="range-image cache shared between runs")
    t.add_argument("--no-classifier-refit", action="store_true",
                   help="keep stage 2's classifier (default: re-fit it on frozen q afterwards, as the shipped model)")
    c = sub.add_parser("classifier", help="re-fit the classifier of a model on frozen q (threedeg.train.classifier)")
    c.add_argument("data", type=Path)
    c.add_argument("model", type=Path)
    c.add_argument("--out", type=Path, default=None, help="model folder to write (default: MODEL in place)")
    c.add_argument("--steps", type=int, default=None)
    c.add_argument("--hidden", type=int, default=None)
    c.add_argument("--seed", type=int, default=None)
    c.add_argument("--yaw-rolls", type=int, default=None, help="yaw-rolled copies per image (default: 0 for 3deg-eq)")
    c.add_argument("--balance", choices=("class", "world"), default=None,
                   help="batches balanced by class, or by class and by world within it (ClassifierFitConfig.balance)")
    c.add_argument("--cache", type=Path, default=None, help="range-image cache shared between runs")
    f = sub.add_parser("finetune", help="stage 2 again from MODEL, then re-fit its classifier")
    f.add_argument("data", type=Path)
    f.add_argument("model", type=Path)
    f.add_argument("out", type=Path)
    f.add_argument("--epochs", type=int, default=0,
                   help="stage-1 epochs first (continued training: hard negatives throughout, lr --lr)")
    f.add_argument("--lr", type=float, default=3e-4, help="stage-1 learning rate of --epochs")
    f.add_argument("--triplets", type=int, default=None, help="triplets per epoch (default TrainConfig's)")
    f.add_argument("--seed", type=int, default=0,
                   help="sampling seed; give another than the model's own so that its triplets are new")
    f.add_argument("--epochs-stage2", type=int, default=5)
    f.add_argument("--lr-stage2", type=float, default=1e-4)
    f.add_argument("--cls-weight", type=float, default=None, help="weight of the classifier loss in stage 2")
    f.add_argument("--threads", type=int, default=None)
    f.add_argument("--cache", type=Path, default=None, help="range-image cache shared between runs")
    f.add_argument("--no-return-prob", type=float, default=None,
                   help="share of anchors given blocks of no return (threedeg.train.augment; default SamplingConfig's)")
    f.add_argument("--with-classifier-worlds", action="store_true",
                   help="train the descriptor on CLASSIFIER_WORLDS and STYLED_WORLDS too (default: TRAIN_WORLDS)")
    f.add_argument("--with-styled-worlds", action="store_true",
                   help="train the descriptor on STYLED_WORLDS too (CLASSIFIER_WORLDS not)")
    from recipe_gpu import add_parser as add_gpu_parser  # beside this file

    add_gpu_parser(sub)
    sh = sub.add_parser("ship", help="copy a trained model folder into the package as the default")
    sh.add_argument("model", type=Path)
    sh.add_argument("--why", type=Path, required=True, help="Markdown: why this variant ships (measured)")
    return ap


def _present(data: Path, worlds) -> list[Path]:
    """The folders of `worlds` that `recipe data` has simulated into `data`."""
    return [data / n for n, *_ in worlds if (data / n / "meta.json").exists()]


def _cmd_ship(a) -> int:
    ship(a.model, a.why.read_text())
    return 0


def _cmd_data(a) -> int:
    simulate_all(a.data, TRAIN_WORLDS + VAL_WORLDS + CLASSIFIER_WORLDS + BLIND_WORLDS, data_root=a.data_root)
    simulate_styled(a.data, data_root=a.data_root)
    return 0


def _cmd_classifier(a) -> int:
    from threedeg.errors import InputError
    from threedeg.train.classifier import ClassifierFitConfig, refit_classifier

    over = {"steps": a.steps, "hidden": a.hidden, "seed": a.seed, "yaw_rolls": a.yaw_rolls, "balance": a.balance}
    ccfg = replace(ClassifierFitConfig(), **{k: v for k, v in over.items() if v is not None})
    try:
        refit_classifier(a.model, classifier_train_dirs(a.data), a.out or a.model, _present(a.data, VAL_WORLDS),
                         ccfg, cache_dir=a.cache)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


def _finetune_config(a):
    """The TrainConfig of `finetune`: continued training (hard negatives throughout) with the given overrides."""
    from threedeg.train.loop import TrainConfig

    cfg = replace(TrainConfig(), epochs=a.epochs, lr=a.lr, epochs_stage2=a.epochs_stage2, lr_stage2=a.lr_stage2,
                  hard_after=0.0, **({"threads": a.threads} if a.threads else {}),
                  **({"triplets_per_epoch": a.triplets} if a.triplets else {}),
                  **({"cls_weight": a.cls_weight} if a.cls_weight is not None else {}))
    if a.no_return_prob is not None:
        cfg = replace(cfg, sampling=replace(cfg.sampling, no_return_prob=a.no_return_prob))
    return cfg


def _cmd_finetune(a) -> int:
    from threedeg.model.export import load_model_folder
    from threedeg.train.classifier import ClassifierFitConfig, refit_classifier
    from threedeg.train.command import run_training

    variant = load_model_folder(a.model)[1].variant
    if a.epochs < 0 or a.epochs_stage2 < 0 or a.epochs + a.epochs_stage2 == 0:
        print("error: finetune: --epochs and --epochs-stage2 must be ≥ 0, not both 0", file=sys.stderr)
        return 2
    cfg = _finetune_config(a)
    steps = ([f"{a.epochs} stage-1 epochs at lr {a.lr:g}"] if a.epochs else []) + \
        ([f"{a.epochs_stage2} stage-2 epochs at lr {a.lr_stage2:g}"] if a.epochs_stage2 else [])
    train = classifier_train_dirs(a.data) if a.with_classifier_worlds else _present(a.data, TRAIN_WORLDS)
    if not a.with_classifier_worlds and a.with_styled_worlds:
        train += _present(a.data, STYLED_WORLDS)
    val = _present(a.data, VAL_WORLDS)
    # The model's folder name, not its path: the card ships, the developer's folders do not.
    run_training(train, a.out, variant, init=a.model, val=val, config=cfg, progress=False, cache_dir=a.cache,
                 seed=a.seed, note=f"Fine-tuned from `{a.model.name}`: {' then '.join(steps)} "
                                   f"({cfg.triplets_per_epoch} triplets each, sampling seed {a.seed}"
                                   + (f", anchors holed with blocks of no return at p {a.no_return_prob:g}"
                                      if a.no_return_prob else "") + ").")
    refit_classifier(a.out, classifier_train_dirs(a.data), a.out, val, ClassifierFitConfig(), cache_dir=a.cache)
    return 0


def _cmd_train(a) -> int:
    from threedeg.train.command import run_training
    from threedeg.train.loop import TrainConfig

    over = {"epochs": a.epochs, "epochs_stage2": a.epochs_stage2, "triplets_per_epoch": a.triplets,
            "yaw_weight": a.yaw_weight, "threads": a.threads}
    cfg = replace(TrainConfig(), **{k: v for k, v in over.items() if v is not None})
    val = _present(a.data, VAL_WORLDS)
    run_training(_present(a.data, TRAIN_WORLDS), a.out, a.variant, val=val, config=cfg, progress=False,
                 note=a.note, cache_dir=a.cache, oreos_out=a.oreos_out, resume=a.resume)
    if a.variant != "oreos" and not a.no_classifier_refit:
        # Stage 2 gives the classifier only a few dozen optimiser steps (768 triplets / 32 per batch × 2 epochs
        # for the shipped model: macro recall 0.723); the re-fit on frozen q gives it thousands (0.877).
        from threedeg.train.classifier import ClassifierFitConfig, refit_classifier

        refit_classifier(a.out, classifier_train_dirs(a.data), a.out, val, ClassifierFitConfig(), cache_dir=a.cache)
    return 0


def _cmd_gpu(a) -> int:
    from recipe_gpu import cmd_gpu

    return cmd_gpu(a)


COMMANDS = {"ship": _cmd_ship, "data": _cmd_data, "classifier": _cmd_classifier, "finetune": _cmd_finetune,
            "train": _cmd_train, "gpu": _cmd_gpu}


def main(argv=None) -> int:
    a = _parser().parse_args(argv)
    return COMMANDS[a.cmd](a)


if __name__ == "__main__":
    raise SystemExit(main())
