"""`threedeg train DIR... --out MODEL_DIR`: sequence folders → a model folder (weights, ONNX, config, card)."""

from __future__ import annotations

import os
import platform
import time
from dataclasses import dataclass, replace
from pathlib import Path

from threedeg.errors import InputError
from threedeg.io.outputs import check_output_dir
from threedeg.model.config import VARIANTS, InputEncoding, ModelConfig, default_net_config, default_spec
from threedeg.train import distributed
from threedeg.train.data import check_lidar, load_sequence_images, open_training_sequence
from threedeg.train.loop import TrainConfig, pick_device, train

CHECKPOINT = "checkpoint"


def model_card(mcfg: ModelConfig, cfg: TrainConfig, train_dirs, val_dirs, result: dict, note: str = "") -> str:
    last_val = next((h["val"] for h in reversed(result["history"]) if "val" in h), None)
    ep = result["epoch_seconds"]
    lines = [f"# threedeg model — variant `{mcfg.variant}`", ""]
    if note:
        lines += [note, ""]
    lines += ["## Training data", ""]
    lines += [f"- train: `{Path(d).name}`" for d in train_dirs]
    lines += [f"- validation (not trained on): `{Path(d).name}`" for d in val_dirs] or ["- validation: none"]
    lines += ["", "## Settings", "",
              (f"- LiDAR `{mcfg.lidar.name}`, image {mcfg.spec.rows} × {mcfg.spec.cols} (one row per beam), "
              f"encoding `{mcfg.encoding.kind}`"),
              f"- network: {mcfg.net.to_dict()}",
              f"- training: {cfg.to_dict()}",
              (f"- time: {sum(ep) / 60:.1f} min of training epochs ({len(ep)} epochs, "
               f"{sum(ep) / max(len(ep), 1):.1f} s each, validation not counted) on "
               f"{platform.processor() or platform.machine()} ({os.cpu_count()} cores visible, shared), "
               f"{result.get('processes', 1)} training process(es)"), ""]
    if last_val:
        lines += ["## Validation (held-out worlds, queries turned by a random yaw)", "",
                  f"- queries: {last_val['queries']}",
                  "- recall@k (3 m): " + ", ".join(f"@{k} {v:.3f}" for k, v in last_val["recall_at_k"].items()),
                  (f"- yaw error before refinement (true nearest place): MAE {last_val['yaw_mae_deg']:.2f}°, "
                  f"STD {last_val['yaw_std_deg']:.2f}°"),
                  f"- classifier macro recall: {last_val.get('classifier_recall')}", ""]
    lines += ["## History", "", "| epoch | stage | loss | val R@1 | val yaw MAE (°) |", "|---|---|---|---|---|"]
    for h in result["history"]:
        v = h.get("val")
        lines.append(f"| {h['epoch']} | {h['stage']} | {h['loss']:.4f} | "
                     f"{v['recall_at_k']['1']:.3f} | {v['yaw_mae_deg']:.2f} |" if v else
                     f"| {h['epoch']} | {h['stage']} | {h['loss']:.4f} | – | – |")
    return "\n".join(lines) + "\n"


def _init_dir(init) -> Path | None:
    from threedeg.model.runtime import DEFAULT_MODEL_DIR

    return None if init is None else DEFAULT_MODEL_DIR if str(init) == "default" else Path(init)


def check_model_out(out: Path, dirs, val=(), init=None) -> Path:
    """Before any work: --out is new, empty or an earlier model folder (its checkpoints are kept), is not the
    shipped model, and neither is nor holds an input (training and --val folders, the --init model)."""
    from threedeg.model.runtime import DEFAULT_MODEL_DIR

    if os.path.realpath(out) == os.path.realpath(DEFAULT_MODEL_DIR):
        raise InputError(f"{out}: is the shipped default model; write the trained model elsewhere")
    return check_output_dir(out, "model", inputs=(*dirs, *val, _init_dir(init)))


@dataclass
class TrainingInputs:
    """What `train` was given, checked: the folders, the model's settings, the --init model (None: new)."""
    dirs: list[Path]
    val: list[Path]
    out: Path
    mcfg: ModelConfig
    init_model: object | None


def check_training_inputs(dirs, out: Path, variant: str = "3deg-eq", init=None, val=(), cols: int = 360,
                          log=print) -> TrainingInputs:
    """Everything checked before any work (and before `--nproc` starts processes): the variant, --out, that
    each folder is a training sequence, the --init model and that the data's LiDAR is the model's."""
    dirs = [Path(d) for d in dirs]
    val = [Path(d) for d in val]
    if not dirs:
        raise InputError("train: give at least one sequence folder")
    if variant not in VARIANTS:
        raise InputError(f"unknown variant '{variant}': use one of {', '.join(VARIANTS)}")
    out = check_model_out(Path(out), dirs, val, init)
    seqs = [open_training_sequence(d) for d in dirs]
    val_seqs = [open_training_sequence(d) for d in val]
    model = None
    if init is not None:
        from threedeg.model.export import load_model_folder

        init_dir = _init_dir(init)
        model, mcfg, _ = load_model_folder(init_dir)
        if mcfg.variant != variant:
            log(f"note: fine-tuning keeps the variant of {init_dir} ('{mcfg.variant}')")
        what = f"the model in {init_dir}"
    else:
        lidar = seqs[0].lidar
        net = default_net_config(variant)
        mcfg = ModelConfig(net, default_spec(lidar, cols), lidar, InputEncoding(range_max_m=lidar.range_max_m))
        what = f"{dirs[0]} (the first training folder)"
    for s in seqs + val_seqs:
        check_lidar(s, mcfg.lidar, what)
    return TrainingInputs(dirs, val, out, mcfg, model)


def _load_images(inp: TrainingInputs, cache: Path, log):
    """(train images, val images, seconds). Under torchrun rank 0 cuts and caches them first; the others then
    read its cache (one writer per cache file)."""
    def load():
        return ([load_sequence_images(d, inp.mcfg.spec, cache) for d in inp.dirs],
                [load_sequence_images(d, inp.mcfg.spec, cache) for d in inp.val])

    t0 = time.perf_counter()
    if distributed.rank() == 0:
        train_imgs, val_imgs = load()
    distributed.barrier()
    if distributed.rank() != 0:
        train_imgs, val_imgs = load()
    prep = time.perf_counter() - t0
    log(f"images: {sum(len(s.images) for s in train_imgs)} train, {sum(len(s.images) for s in val_imgs)} val "
        f"({prep:.0f} s)")
    return train_imgs, val_imgs, prep


def _quiet(_msg):
    return None


def run_training(dirs, out: Path, variant: str = "3deg-eq", init=None, epochs=None, val=(), device="auto", seed=0,
                 resume=False, config: TrainConfig | None = None, cols: int = 360, progress: bool = True,
                 note: str = "", log=print, cache_dir: Path | None = None, oreos_out: Path | None = None) -> dict:
    """The body of cmd_train, with the training config exposed for scripts and tests. Under torchrun every
    process runs it; rank 0 alone speaks and writes the model folder, the others wait for it at a barrier."""
    rank = distributed.rank()
    log = log if rank == 0 else _quiet
    joined = distributed.start(pick_device(device))
    inp = check_training_inputs(dirs, out, variant, init, val, cols, log)
    distributed.barrier()  # every process has checked --out before rank 0 writes into it
    dirs, val, out, mcfg = inp.dirs, inp.val, inp.out, inp.mcfg
    import torch

    from threedeg.model.networks import ThreeDEG

    torch.manual_seed(seed)
    model = inp.init_model or ThreeDEG(mcfg.net, mcfg.spec.rows, mcfg.spec.cols, mcfg.encoding.range_max_m)
    cfg = config or TrainConfig()
    cfg = replace(cfg, seed=seed, **({"epochs": int(epochs)} if epochs is not None else {}))
    if cfg.epochs < 0:
        raise InputError("--epochs must be ≥ 0")
    cache = Path(cache_dir) if cache_dir is not None else out / CHECKPOINT / "cache"
    train_imgs, val_imgs, prep = _load_images(inp, cache, log)

    def save_oreos(stage1_model, state):
        """The paper's stage 1 is OREOS: export it (the same net without the classifier) for comparison."""
        from threedeg.model.export import save_model

        net = replace(mcfg.net, variant="oreos")
        oreos = ThreeDEG(net, mcfg.spec.rows, mcfg.spec.cols, mcfg.encoding.range_max_m)
        oreos.load_state_dict({k: v for k, v in stage1_model.state_dict().items()
                               if not k.startswith("classifier.")})
        ocfg = replace(mcfg, net=net)
        res = {**state, "seconds": time.perf_counter() - t_train, "processes": distributed.world_size()}
        save_model(oreos, ocfg, oreos_out, card=model_card(ocfg, cfg, dirs, val, res, note),
                   training=_training_record(dirs, val, seed, res))
        stage1_model.train()

    t_train = time.perf_counter()
    hook = save_oreos if (oreos_out is not None and mcfg.variant == "3deg") else None
    result = train(model, mcfg, train_imgs, val_imgs, cfg, device=device, checkpoint_dir=out / CHECKPOINT,
                   resume=resume, progress=progress, log=log, on_stage1_end=hook)
    result["preprocess_seconds"] = prep
    result["processes"] = distributed.world_size()
    if rank == 0:
        from threedeg.model.export import save_model

        save_model(model.cpu(), mcfg, out, card=model_card(mcfg, cfg, dirs, val, result, note),
                   training=_training_record(dirs, val, seed, result))
    distributed.barrier()  # the model folder is whole before any process returns
    if joined:
        distributed.finish()
    return result


def _training_record(dirs, val, seed, result: dict) -> dict:
    return {"train": [d.name for d in dirs], "val": [d.name for d in val], "seed": seed,
            "seconds": round(result["seconds"], 1), "processes": result.get("processes", 1),
            "history": result["history"]}


def _child_args(dirs, out, variant, init, epochs, val, device, seed, resume, no_return_prob, threads,
                epochs_stage2, triplets) -> list[str]:
    """The arguments of `python -m threedeg.train` (the `train` command's own) in each process. Not --nproc: the
    launcher would take it for an abbreviation of its --nproc-per-node (each process has WORLD_SIZE)."""
    args = ["--out", str(out), "--variant", variant, "--device", device, "--seed", str(seed),
            "--no-return-prob", repr(float(no_return_prob)), "--threads", str(threads)]
    args += ["--init", str(init)] if init is not None else []
    args += ["--epochs", str(epochs)] if epochs is not None else []
    args += ["--epochs-stage2", str(epochs_stage2)] if epochs_stage2 is not None else []
    args += ["--triplets", str(triplets)] if triplets is not None else []
    args += [a for v in val for a in ("--val", str(v))]
    args += ["--resume"] if resume else []
    return [*args, "--", *map(str, dirs)]


def _check_processes(nproc: int, device: str, threads: int | None) -> int:
    """The CPU threads of each process, after checking `--nproc` (or the processes torchrun started)."""
    from threedeg.train.launch import check_processes, launched_by_torchrun, threads_per_process

    local = nproc
    if launched_by_torchrun():
        world, local = distributed.world_size(), int(os.environ.get("LOCAL_WORLD_SIZE", "1"))
        if nproc not in (1, world):
            raise InputError(f"--nproc {nproc}: torchrun started {world} processes")
    check_processes(nproc, device, local)
    return threads_per_process(local, threads)


def cmd_train(dirs, out, variant="3deg-eq", init=None, epochs=None, val=(), device="auto", seed=0,
              resume=False, classifier_only=False, no_return_prob: float = 0.0, nproc: int = 1,
              threads: int | None = None, epochs_stage2: int | None = None, triplets: int | None = None) -> int:
    threads = _check_processes(nproc, device, threads)
    if not classifier_only:  # before any work (the re-fit checks its own --out below, against its --init)
        out = check_model_out(Path(out), dirs, val, init)
    try:
        import torch  # noqa: F401
    except ImportError:
        raise InputError("train: PyTorch is not installed (pip install 'threedeg[train]')") from None
    if classifier_only:
        if nproc != 1:
            raise InputError("train --classifier-only: runs in one process (seconds); leave out --nproc")
        return _refit_only(dirs, out, init, val, seed)
    if device not in ("auto", "cpu", "cuda") and not str(device).startswith("cuda:"):
        raise InputError(f"--device: use cpu, cuda or auto, not '{device}'")
    if not 0.0 <= float(no_return_prob) <= 1.0:
        raise InputError(f"--no-return-prob: a share from 0 to 1, not {no_return_prob}")
    for name, value in (("--epochs", epochs), ("--epochs-stage2", epochs_stage2)):
        if value is not None and value < 0:
            raise InputError(f"{name}: at least 0, not {value}")
    if triplets is not None and triplets < 1:
        raise InputError(f"--triplets: at least 1, not {triplets}")
    if nproc > 1 and not distributed.is_distributed():
        from threedeg.train.launch import launch

        check_training_inputs(dirs, out, variant, init, val, log=_quiet)  # all bad input before any process
        args = _child_args(dirs, out, variant, init, epochs, val, device, seed, resume, no_return_prob, threads,
                           epochs_stage2, triplets)
        return launch(["-m", "threedeg.train", *args], nproc, threads)
    base = TrainConfig()
    sizes = {k: v for k, v in (("epochs_stage2", epochs_stage2), ("triplets_per_epoch", triplets)) if v is not None}
    config = replace(base, threads=threads, sampling=replace(base.sampling, no_return_prob=float(no_return_prob)),
                     **sizes)
    run_training(dirs, Path(out), variant, init, epochs, list(val), device, seed, resume, config=config)
    return 0


def _refit_only(dirs, out, init, val, seed) -> int:
    """The head alone on frozen q of the --init model (threedeg.train.classifier): variant, epochs, device and
    resume do not apply."""
    from threedeg.model.runtime import DEFAULT_MODEL_DIR
    from threedeg.train.classifier import ClassifierFitConfig, refit_classifier

    if init is None:
        raise InputError("train --classifier-only: give the model to re-fit with --init (a folder or 'default')")
    init_dir = DEFAULT_MODEL_DIR if str(init) == "default" else Path(init)
    if os.path.realpath(out) == os.path.realpath(init_dir):
        raise InputError(f"{out}: is the --init model; write the re-fitted model to a new --out folder (the "
                         "model it is made from stays as it is)")
    out = check_model_out(Path(out), dirs, val, init)
    r = refit_classifier(init_dir, [Path(d) for d in dirs], Path(out), [Path(d) for d in val],
                         ClassifierFitConfig(seed=seed))
    if r["after"] is None:
        print(f"{out}: classifier re-fitted (no --val folders: no held-out figure)")
    return 0
