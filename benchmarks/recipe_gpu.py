"""`python benchmarks/recipe.py gpu DATA_DIR OUT [--nproc N]`: the shipped model retrained from scratch on GPUs.

The shipped model's training steps (recipe.py's docstring: `train`, then the `finetune`s, each followed by the
classifier re-fit) run back to back, on CUDA with bf16 autocast, in N processes (one per GPU, NCCL, through
threedeg.train.launch), with GPU-sized batches: `--batch` triplets per process and step (256) instead of 32, each
step's triplets per epoch scaled by the same factor (`--triplet-scale`, default batch / 32) so that an epoch has as
many optimiser steps on one GPU as on the CPU, at the same learning rates. On N GPUs the triplets of an epoch are
shared out (N times fewer steps per process, an effective batch N times larger).

OUT/<step>/ holds each step's model, OUT/<step>.done marks a step finished (a rerun skips it; a step stopped half
way resumes from its checkpoint); the last step's folder is the model. DATA_DIR is the one `recipe.py data` fills;
the world lists are recipe.py's as they are now (a world added since a step of the shipped model was trained is in
that step's data too). Images are cut once into --cache (default OUT/cache).

Not run yet: it needs a CUDA device, and none was at hand when it was written, so how long it takes (the aim is
≤ 1 hour on one GPU) and whether the larger batches at the CPU's learning rates train as well are unmeasured.
`--dry-run` checks the arguments and the data and prints the plan on any machine.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

CPU_BATCH = 32  # TrainConfig's batch, which the shipped model's steps were run with


@dataclass(frozen=True)
class Step:
    name: str
    epochs: int  # stage 1
    epochs_stage2: int
    triplets: int | None  # per epoch at batch 32 (None: TrainConfig's)
    seed: int
    lr: float = 3e-4  # finetune's stage-1 rate (the first step: TrainConfig's)
    lr_stage2: float = 1e-4
    classifier_worlds: bool = False  # finetune --with-classifier-worlds (as it was: without STYLED_WORLDS)
    styled_worlds: bool = False  # finetune --with-styled-worlds
    no_return_prob: float | None = None
    first: bool = False  # `recipe.py train` from scratch, not a finetune


# recipe.py's docstring, in order.
STEPS = [
    Step("1-train", 8, 3, 4096, 0, first=True),
    Step("2-finetune", 0, 5, None, 0),
    Step("3-continue", 10, 0, 4096, 1),
    Step("4-finetune", 0, 5, 2048, 2, classifier_worlds=True),
    Step("5-finetune", 0, 5, 2048, 3, classifier_worlds=True),
    Step("6-continue", 6, 4, 4096, 5, classifier_worlds=True),
    Step("7-continue", 4, 4, 4096, 8, classifier_worlds=True),
    Step("8-holes", 0, 5, 2048, 10, classifier_worlds=True, no_return_prob=0.5),
    Step("9-styled", 4, 3, 4096, 12, no_return_prob=0.5, styled_worlds=True),
]


def add_parser(sub) -> None:
    import argparse

    g = sub.add_parser("gpu", help="retrain the shipped model from scratch on CUDA GPUs (never run yet: needs a GPU; "
                                   "--dry-run checks and prints the plan anywhere)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g.add_argument("data", type=Path)
    g.add_argument("out", type=Path)
    g.add_argument("--nproc", type=int, default=1, help="processes, one per GPU (1 to 64)")
    g.add_argument("--batch", type=int, default=256, help="triplets per process and optimiser step")
    g.add_argument("--triplet-scale", type=float, default=None, help="factor on each step's triplets per epoch "
                                                                     "(default --batch / 32)")
    g.add_argument("--threads", type=int, default=None, help="CPU threads per process (default: the CPUs / --nproc)")
    g.add_argument("--cache", type=Path, default=None, help="range-image cache (default OUT/cache)")
    g.add_argument("--dry-run", action="store_true", help="check the arguments and the data, print the plan, stop")


def _config(step: Step, a):
    """The step's TrainConfig as recipe.py builds it, at GPU size."""
    from dataclasses import replace
    from types import SimpleNamespace

    from recipe import _finetune_config

    from threedeg.train.loop import TrainConfig

    base = TrainConfig()
    scale = a.triplet_scale or a.batch / CPU_BATCH
    triplets = round((step.triplets or base.triplets_per_epoch) * scale)
    if step.first:
        cfg = replace(base, epochs=step.epochs, epochs_stage2=step.epochs_stage2)
    else:
        cfg = _finetune_config(SimpleNamespace(epochs=step.epochs, lr=step.lr, epochs_stage2=step.epochs_stage2,
                                               lr_stage2=step.lr_stage2, threads=None, triplets=None,
                                               cls_weight=None, no_return_prob=step.no_return_prob))
    return replace(cfg, triplets_per_epoch=triplets, batch=a.batch, threads=a.threads)


def _worlds(step: Step, data: Path) -> tuple[list[Path], list[Path]]:
    from recipe import CLASSIFIER_SKIP, CLASSIFIER_WORLDS, STYLED_WORLDS, TRAIN_WORLDS, VAL_WORLDS, _present

    train = _present(data, [w for w in TRAIN_WORLDS if w[0] not in CLASSIFIER_SKIP] if step.classifier_worlds
                     else TRAIN_WORLDS)
    # Steps 4–8 were run before STYLED_WORLDS existed; only the last step trains on them.
    train += _present(data, CLASSIFIER_WORLDS) if step.classifier_worlds else []
    train += _present(data, STYLED_WORLDS) if step.styled_worlds else []
    return train, _present(data, VAL_WORLDS)


def _check(a) -> str | None:
    """What is wrong with the arguments or the data (None: nothing), before any process starts."""
    from recipe import TRAIN_WORLDS, _present

    if not 1 <= a.nproc <= 64:
        return f"gpu: --nproc from 1 to 64, not {a.nproc}"
    if a.batch < 1 or (a.triplet_scale is not None and a.triplet_scale <= 0):
        return "gpu: --batch and --triplet-scale must be positive"
    if a.threads is not None and a.threads < 1:
        return f"gpu: --threads at least 1, not {a.threads}"
    if not a.data.is_dir() or not _present(a.data, TRAIN_WORLDS):
        return f"gpu: {a.data}: no training worlds (run `python benchmarks/recipe.py data {a.data}` first)"
    if a.out.exists() and not a.out.is_dir():
        return f"gpu: {a.out}: exists and is not a folder"
    if a.dry_run:
        return None
    import torch

    gpus = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if gpus < a.nproc:
        return (f"gpu: {gpus} CUDA device{'s' * (gpus != 1)} visible for --nproc {a.nproc} (the CPU recipe is "
                "`recipe.py train` and `finetune`; --dry-run prints this one's plan)")
    return None


def cmd_gpu(a) -> int:
    problem = _check(a)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    from threedeg.train.launch import threads_per_process

    a.threads = threads_per_process(a.nproc, a.threads)
    if a.dry_run:
        for step in STEPS:
            cfg = _config(step, a)
            train, val = _worlds(step, a.data)
            print(json.dumps({"step": step.name, "init": "none" if step.first else "the step before",
                              "epochs": cfg.epochs, "epochs_stage2": cfg.epochs_stage2,
                              "triplets_per_epoch": cfg.triplets_per_epoch, "batch_per_process": cfg.batch,
                              "steps_per_epoch_per_process": max(1, cfg.triplets_per_epoch // (cfg.batch * a.nproc)),
                              "lr": cfg.lr, "lr_stage2": cfg.lr_stage2, "seed": step.seed,
                              "no_return_prob": cfg.sampling.no_return_prob, "train_worlds": len(train),
                              "val_worlds": len(val)}))
        return 0
    from threedeg.train.launch import launch

    args = [str(a.data), str(a.out), "--batch", str(a.batch), "--threads", str(a.threads),
            "--cache", str(a.cache or a.out / "cache")]
    args += ["--triplet-scale", repr(a.triplet_scale)] if a.triplet_scale else []
    return launch([str(Path(__file__).resolve()), *args], a.nproc, a.threads)


def _run_steps(a) -> None:
    """Each process of the launch: every step not yet done, rank 0 re-fitting the classifier after each."""
    import torch
    from recipe import classifier_train_dirs

    from threedeg.train import distributed
    from threedeg.train.classifier import ClassifierFitConfig, refit_classifier
    from threedeg.train.command import run_training

    dev = torch.device("cuda", distributed.local_rank()) if a.device == "cuda" else torch.device("cpu")
    joined = distributed.start(dev)
    previous = None
    for step in STEPS:
        out = a.out / step.name
        if not (a.out / f"{step.name}.done").exists():
            cfg = _config(step, a)
            train, val = _worlds(step, a.data)
            run_training(train, out, "3deg-eq", init=None if step.first else str(previous), val=val, config=cfg,
                         device=a.device, seed=step.seed, resume=True, progress=False, cache_dir=a.cache,
                         note=f"GPU recipe (benchmarks/recipe_gpu.py), step {step.name}: {cfg.epochs} stage-1 and "
                              f"{cfg.epochs_stage2} stage-2 epochs of {cfg.triplets_per_epoch} triplets, batch "
                              f"{cfg.batch} in each of {distributed.world_size()} processes, seed {step.seed}.")
            if distributed.rank() == 0:
                refit_classifier(out, classifier_train_dirs(a.data), out, val, ClassifierFitConfig(),
                                 cache_dir=a.cache)
                (a.out / f"{step.name}.done").write_text("")
            distributed.barrier()
        previous = out
    if distributed.rank() == 0:
        print(f"model: {previous}")
    if joined:
        distributed.finish()


def _worker_main(argv: list[str]) -> int:
    import argparse

    w = argparse.ArgumentParser(description="one process of `recipe.py gpu` (it starts these itself)")
    w.add_argument("data", type=Path)
    w.add_argument("out", type=Path)
    w.add_argument("--batch", type=int, required=True)
    w.add_argument("--threads", type=int, required=True)
    w.add_argument("--cache", type=Path, required=True)
    w.add_argument("--triplet-scale", type=float, default=None)
    w.add_argument("--device", default="cuda", help="cuda (cpu: only to try the steps out on tiny sizes)")
    a = w.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    _run_steps(a)
    return 0


if __name__ == "__main__":
    raise SystemExit(_worker_main(sys.argv[1:]))
