"""The training procedure (docs/design.md, "The equations"): stage 1 (place + yaw, no classifier), stage 2
(fine-tuning with
the classifier on class-balanced resampled anchors, label smoothing). Adam, fixed seeds, validation
recall@1 and yaw error each epoch, safetensors checkpoints with resume, CPU or CUDA (bf16 autocast), DDP
under torchrun (threedeg.train.distributed; docs/design.md, "Distributed training").
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from threedeg.errors import InputError
from threedeg.evaluate.metrics import classifier_recall, recall_and_yaw, roll_queries
from threedeg.model.config import ModelConfig
from threedeg.model.losses import (
    correlation_yaw_loss,
    multiclass_hinge_loss,
    triplet_loss,
    yaw_loss,
    yaw_to_shift,
)
from threedeg.model.networks import ThreeDEG, correlation_logits
from threedeg.model.yaw import yaw_from_features, yaw_from_head
from threedeg.train import distributed
from threedeg.train.data import SequenceImages
from threedeg.train.sampling import SamplingConfig, TripletPool, epoch_share


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 8  # stage 1
    epochs_stage2: int = 3
    triplets_per_epoch: int = 1024
    batch: int = 32
    lr: float = 1e-3
    lr_stage2: float = 3e-4
    # The classifier starts from scratch in stage 2 while the descriptor only fine-tunes: at 3e-4 for two
    # short epochs its scores stayed equal (hinge ≈ 2, recall 1/3 on the first runs), hence its own rate.
    lr_classifier: float = 3e-3
    margin: float = 0.5
    label_smoothing: float = 0.1
    yaw_weight: float = 1.0  # 0 drops the yaw loss (3deg-eq: correlation cross-entropy)
    cls_weight: float = 1.0
    corr_temperature: float = 0.05
    hard_after: float = 0.5  # share of stage-1 epochs with easy negatives before the switch to 3–6 m
    # Yaw-head curriculum (oreos/3deg only; 3deg-eq's correlation is exactly equivariant and needs none):
    # stage 1 starts with rolls within ±start·180° and widens them linearly to any roll over `share` of its
    # steps. The head maps (w_query, w_candidate) to (cos δθ, sin δθ); with any roll from the start, the
    # target has zero mean given either input alone, so the gradient at initialisation carries no signal and
    # the loss sat at 0.500 for whole trainings. `python benchmarks/bench_yaw_head.py --data DATA` (8 images,
    # 1000 steps): any roll, loss 0.499 and MAE 86° on fresh any-roll pairs; start 0.1, loss 0.002 and MAE 1.9°.
    # start = 1 is the paper's sampling.
    yaw_curriculum_start: float = 0.1
    yaw_curriculum_share: float = 0.5
    seed: int = 0
    threads: int = 2
    val_seed: int = 1234
    sampling: SamplingConfig = field(default_factory=SamplingConfig)

    def to_dict(self) -> dict:
        return asdict(self)


class TripletObjective(nn.Module):
    """L = L_pr + w_θ L_θ (+ w_c L_c in stage 2) on a triplet batch; one module so DDP can wrap it. With `bf16`
    (CUDA) the descriptor runs under bf16 autocast."""

    def __init__(self, model: ThreeDEG, cfg: TrainConfig, bf16: bool = False):
        super().__init__()
        self.model = model
        self.cfg = cfg
        self.bf16 = bf16

    def forward(self, a, p, n, delta, label_a, label_p, use_classifier: bool):
        b = a.shape[0]
        with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=self.bf16):
            q, w = self.model.descriptor(torch.cat([a, p, n]))
        # The losses in fp32: the correlation's FFT has no bf16 kernel, and the margins are small differences.
        q, w = q.float(), w.float()
        qa, qp, qn = q[:b], q[b:2 * b], q[2 * b:]
        wa, wp = w[:b], w[b:2 * b]
        parts = {"place": triplet_loss(qa, qp, qn, self.cfg.margin)}
        if self.model.cfg.equivariant:
            corr = correlation_logits(wa, wp)
            parts["yaw"] = correlation_yaw_loss(corr, yaw_to_shift(delta, w.shape[-1]), self.cfg.corr_temperature)
        else:
            parts["yaw"] = yaw_loss(self.model.yaw_head(wa, wp), delta)
        total = parts["place"] + self.cfg.yaw_weight * parts["yaw"]
        if use_classifier and self.model.classifier is not None:
            labels = torch.cat([label_a, label_p])
            ok = labels >= 0
            if bool(ok.any()):
                scores = self.model.classifier(torch.cat([qa, qp])[ok])
                parts["class"] = multiclass_hinge_loss(scores, labels[ok], self.cfg.label_smoothing)
                total = total + self.cfg.cls_weight * parts["class"]
        return total, parts


def pick_device(name: str) -> torch.device:
    if "LOCAL_RANK" in os.environ and torch.cuda.is_available() and name in ("auto", "cuda"):
        return torch.device("cuda", int(os.environ["LOCAL_RANK"]))
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


@torch.no_grad()
def describe_torch(model: ThreeDEG, images: np.ndarray, device, batch: int = 128):
    model.eval()
    qs, ws, ps = [], [], []
    for s in range(0, len(images), batch):
        x = torch.from_numpy(np.ascontiguousarray(images[s:s + batch])).to(device)
        q, w = model.descriptor(x)
        qs.append(q.cpu().numpy())
        ws.append(w.cpu().numpy())
        if model.classifier is not None:
            ps.append(torch.softmax(model.classifier(q), -1).cpu().numpy())
    return np.concatenate(qs), np.concatenate(ws), (np.concatenate(ps) if ps else None)


def torch_yaw_fn(model: ThreeDEG, device) -> Callable:
    if model.cfg.equivariant:
        return lambda wq, wc: yaw_from_features(wq, wc).yaw_rad

    @torch.no_grad()
    def head(wq, wc):
        wq_t = torch.from_numpy(np.repeat(wq[None], len(wc), 0)).to(device)
        return yaw_from_head(model.yaw_head(wq_t, torch.from_numpy(wc).to(device)).cpu().numpy())
    return head


def validate(model: ThreeDEG, sequences: list[SequenceImages], device, seed: int = 1234,
             roll: bool = True) -> dict:
    """Each sequence's scans (turned by a random yaw when `roll`) located among its own submaps."""
    rng = np.random.default_rng(seed)
    per = []
    all_probs, all_labels = [], []
    for s in sequences:
        q_imgs, q_poses = (roll_queries(s.scan_images, s.scan_poses, rng) if roll
                           else (s.scan_images, s.scan_poses))
        pq, pw, _ = describe_torch(model, s.map_images, device)
        qq, qw, probs = describe_torch(model, q_imgs, device)
        per.append(recall_and_yaw(pq, pw, s.map_poses, qq, qw, q_poses, torch_yaw_fn(model, device)))
        if probs is not None:
            all_probs.append(probs)
            all_labels.append(s.scan_labels)
    n = np.array([r["queries"] for r in per], float)
    def wsum(key):
        return float(np.nansum([r[key] * k for r, k in zip(per, n)]) / max(n.sum(), 1))
    out = {"queries": int(n.sum()),
           "recall_at_k": {k: float(sum(r["recall_at_k"][k] * c for r, c in zip(per, n)) / max(n.sum(), 1))
                           for k in per[0]["recall_at_k"]},
           "yaw_mae_deg": wsum("yaw_mae_deg"), "yaw_std_deg": wsum("yaw_std_deg"),
           "top1_yaw_mae_deg": wsum("top1_yaw_mae_deg")}
    out.update(classifier_recall(np.concatenate(all_probs) if all_probs else None,
                                 np.concatenate(all_labels) if all_labels else np.zeros(0, int)))
    return out


# -- checkpoints ------------------------------------------------------------------------------------------
def save_checkpoint(folder: Path, model: ThreeDEG, opt: torch.optim.Optimizer, state: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    for _i, (pid, st) in enumerate(opt.state_dict()["state"].items()):
        for key, val in st.items():
            tensors[f"opt.{pid}.{key}"] = torch.as_tensor(val).detach().cpu().contiguous()
    tmp = folder / "state.safetensors.tmp"
    save_file(tensors, str(tmp))
    tmp.rename(folder / "state.safetensors")
    (folder / "state.json.tmp").write_text(json.dumps(state, indent=2))
    (folder / "state.json.tmp").rename(folder / "state.json")


def load_checkpoint(folder: Path, model: ThreeDEG) -> tuple[dict, dict]:
    """Loads the weights into `model`; returns (state json, optimizer state dict 'state' part)."""
    tensors = load_file(str(folder / "state.safetensors"))
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    opt_state: dict = {}
    for k, v in tensors.items():
        if k.startswith("opt."):
            _, pid, key = k.split(".", 2)
            opt_state.setdefault(int(pid), {})[key] = v
    return json.loads((folder / "state.json").read_text()), opt_state


def _make_optimizer(model: ThreeDEG, stage: int, cfg: TrainConfig):
    if stage == 1 or model.classifier is None:
        return torch.optim.Adam(model.parameters(), lr=cfg.lr if stage == 1 else cfg.lr_stage2)
    cls = list(model.classifier.parameters())
    ids = {id(p) for p in cls}
    rest = [p for p in model.parameters() if id(p) not in ids]
    return torch.optim.Adam([{"params": rest, "lr": cfg.lr_stage2}, {"params": cls, "lr": cfg.lr_classifier}])


def roll_range(model: ThreeDEG, cfg: TrainConfig, stage: int, step: int, steps_per_epoch: int) -> float:
    """The yaw augmentation's range (fraction of ±180°) at a global step of the curriculum."""
    if model.yaw_head is None or stage != 1 or cfg.yaw_curriculum_start >= 1.0:
        return 1.0
    ramp = max(1.0, cfg.yaw_curriculum_share * cfg.epochs * steps_per_epoch)
    start = cfg.yaw_curriculum_start
    return min(1.0, start + (1.0 - start) * step / ramp)


# -- the loop ---------------------------------------------------------------------------------------------
def _start_processes(device: str, cfg: TrainConfig):
    """The device, and this process's rank among ``world`` (DDP under torchrun, else 0 of 1)."""
    dev = pick_device(device)
    distributed.start(dev)
    torch.manual_seed(cfg.seed)
    if dev.type == "cpu":
        torch.set_num_threads(max(1, cfg.threads))
    return dev, distributed.is_distributed(), distributed.rank(), distributed.world_size()


def _resume(checkpoint_dir: Path, model: ThreeDEG, dev, cfg: TrainConfig, total_epochs: int, log):
    """The training state and the optimiser of the stage it stopped in, from the checkpoint (every process
    reads the same file: the same weights and optimiser state everywhere)."""
    state, opt_state = load_checkpoint(checkpoint_dir, model)
    model.to(dev)
    stage = 1 if state["epoch"] < cfg.epochs else 2
    opt = _make_optimizer(model, stage, cfg)
    if state.get("stage") == stage and opt_state:
        sd = opt.state_dict()
        sd["state"] = {pid: {k: v.to(dev) if k != "step" else v for k, v in st.items()}
                       for pid, st in opt_state.items()}
        opt.load_state_dict(sd)
    log(f"resumed at epoch {state['epoch']} of {total_epochs}")
    return state, opt


LOSS_PARTS = ("loss", "place", "yaw", "class")


def _epoch_means(sums: dict[str, float], steps: int, world: int, dev) -> dict[str, float]:
    """The epoch's mean of each loss part over the steps of all processes (parts no step had are left out)."""
    if world == 1:
        return {k: v / steps for k, v in sums.items()}
    totals = distributed.sum_over_processes([sums.get(k, 0.0) for k in LOSS_PARTS]
                                            + [float(k in sums) for k in LOSS_PARTS], dev)
    return {k: totals[i] / (steps * world) for i, k in enumerate(LOSS_PARTS) if totals[len(LOSS_PARTS) + i] > 0}


def _run_epoch(model, objective, opt, pool, cfg: TrainConfig, epoch: int, rank: int, world: int, steps: int,
               dev, advance) -> tuple[int, bool, dict[str, float]]:
    """One epoch of optimiser steps: (stage, whether negatives were hard, summed losses). Each process draws
    its anchors from its own share of the epoch (threedeg.train.sampling.epoch_share)."""
    stage = 1 if epoch < cfg.epochs else 2
    hard = stage == 2 or epoch >= round(cfg.hard_after * cfg.epochs)
    rng = np.random.default_rng([cfg.seed, epoch, rank])
    share = epoch_share(len(pool), cfg.seed, epoch, rank, world)
    model.train()
    sums: dict[str, float] = {}

    def t(x):
        return torch.from_numpy(np.ascontiguousarray(x)).to(dev)

    for step in range(steps):
        slots = (pool.balanced_slots(rng, cfg.batch, share) if stage == 2
                 else share[rng.integers(0, len(share), cfg.batch)])
        tb = pool.sample(rng, slots, hard, roll_range(model, cfg, stage, epoch * steps + step, steps))
        loss, parts = objective(t(tb.anchor), t(tb.positive), t(tb.negative), t(tb.delta_theta),
                                t(tb.anchor_label), t(tb.positive_label), stage == 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        for k, v in {"loss": loss, **parts}.items():
            sums[k] = sums.get(k, 0.0) + float(v.detach())
        advance()
    return stage, hard, sums


def _validate_and_log(record: dict, seconds: float, model, val_seqs, dev, cfg: TrainConfig, total_epochs: int,
                      log) -> None:
    """Rank 0's validation figures (into ``record``) and the epoch's line."""
    epoch, stage = record["epoch"], record["stage"]
    if val_seqs:
        v = validate(model, val_seqs, dev, cfg.val_seed)
        record["val"] = v
        cr = v.get("classifier_recall")
        log(f"epoch {epoch}/{total_epochs} stage {stage} loss {record['loss']:.4f} "
            f"val R@1 {v['recall_at_k']['1']:.3f} yaw MAE {v['yaw_mae_deg']:.1f}°"
            + (f" cls recall {cr:.3f}" if cr is not None else "") + f" ({seconds:.0f} s)")
    else:
        log(f"epoch {epoch}/{total_epochs} stage {stage} loss {record['loss']:.4f} ({seconds:.0f} s)")


def _triplet_pool(train_seqs: list[SequenceImages], cfg: TrainConfig, world: int) -> TripletPool:
    pool = TripletPool(train_seqs, cfg.sampling)
    if len(pool) == 0:
        raise InputError("training data: no scan has a map place or another scan within "
                         f"{cfg.sampling.positive_m} m (poses in another frame than the map?)")
    if len(pool) < world:
        raise InputError(f"training data: {len(pool)} anchor scans for {world} processes (fewer processes)")
    return pool


def train(model: ThreeDEG, mcfg: ModelConfig, train_seqs: list[SequenceImages], val_seqs: list[SequenceImages],
          cfg: TrainConfig, device: str = "auto", checkpoint_dir: Path | None = None, resume: bool = False,
          progress: bool = True, log: Callable[[str], None] = print,
          on_stage1_end: Callable[[ThreeDEG, dict], None] | None = None) -> dict:
    """Train in place; returns {"history": [...], "seconds": ..., "epoch_seconds": [...]}. Under torchrun each
    process trains its share of every epoch's triplets; rank 0 alone validates, logs and checkpoints."""
    dev, is_distributed, rank, world = _start_processes(device, cfg)
    model.to(dev)
    pool = _triplet_pool(train_seqs, cfg, world)
    total_epochs = cfg.epochs + (cfg.epochs_stage2 if model.classifier is not None else 0)
    state = {"epoch": 0, "history": [], "epoch_seconds": []}
    opt = _make_optimizer(model, 1, cfg)
    if resume and checkpoint_dir is not None and (checkpoint_dir / "state.json").exists():
        state, opt = _resume(checkpoint_dir, model, dev, cfg, total_epochs, log)
    objective: nn.Module = TripletObjective(model, cfg, bf16=dev.type == "cuda")
    if is_distributed:
        objective = nn.parallel.DistributedDataParallel(
            objective, device_ids=[dev.index] if dev.type == "cuda" else None, find_unused_parameters=True)
    steps = max(1, cfg.triplets_per_epoch // (cfg.batch * world))
    t_start = time.perf_counter()
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeRemainingColumn(), transient=True, disable=not progress or rank != 0) as bar:
        task = bar.add_task("training", total=(total_epochs - state["epoch"]) * steps)
        for epoch in range(state["epoch"], total_epochs):
            if epoch == cfg.epochs and state.get("stage") != 2:
                opt = _make_optimizer(model, 2, cfg)
            t0 = time.perf_counter()
            stage, hard, sums = _run_epoch(model, objective, opt, pool, cfg, epoch, rank, world, steps, dev,
                                           lambda: bar.advance(task))
            seconds = time.perf_counter() - t0
            record = {"epoch": epoch + 1, "stage": stage, "hard_negatives": hard, "seconds": round(seconds, 2),
                      **_epoch_means(sums, steps, world, dev)}
            if rank == 0:
                _validate_and_log(record, seconds, model, val_seqs, dev, cfg, total_epochs, log)
            state["history"].append(record)
            state["epoch_seconds"].append(seconds)
            state["epoch"] = epoch + 1
            state["stage"] = stage
            if rank == 0 and checkpoint_dir is not None:
                save_checkpoint(checkpoint_dir, model, opt, state)
            if rank == 0 and on_stage1_end is not None and epoch + 1 == cfg.epochs:
                on_stage1_end(model, state)
    state["seconds"] = time.perf_counter() - t_start
    distributed.barrier()
    return state
