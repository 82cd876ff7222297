"""Training throughput in 1 and N processes (issue 20): triplets per second of `threedeg train`'s loop.

    python benchmarks/bench_train_scaling.py [--epochs 3] [--triplets 256] [--gpu-batch 256] [--gpu-triplets 16384]

What it trains: the shipped model's network (3deg-eq at its default size, 16 × 360 images of a VLP-16) from scratch,
stage 1 only, on a procedural tunnel (threedeg.train.synthetic, 60 m, made in a temp folder: numpy only, no shared
data), through the real launcher (threedeg.train.launch: torchrun, gloo on CPU or NCCL on CUDA, DDP, the
distributed sampler), one launch per setting. Throughput is an epoch's triplets over its seconds as rank 0 measures
them (the training history in config.json), the median over the epochs after the first (warm-up); process start,
image cutting, validation and export are not counted.

CPU, with 2 threads in all: 1 process × 2 threads against 2 processes × 1 thread (the scaling ratio), and 1 process
× 1 thread; batch 32 (TrainConfig's). CUDA, when there is a GPU: 1 to N processes, one per GPU, bf16 autocast,
batch --gpu-batch. The machine's load average is printed beside each figure: other work on the same cores lowers
the CPU figures. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
from pathlib import Path


def _worker(a) -> int:
    """One process of a launch: the training, through threedeg.train.command.run_training."""
    from threedeg.train.command import run_training
    from threedeg.train.loop import TrainConfig

    cfg = TrainConfig(epochs=a.epochs, epochs_stage2=0, triplets_per_epoch=a.triplets, batch=a.batch,
                      threads=a.threads)
    run_training([a.data], a.out, "3deg-eq", config=cfg, device=a.device, progress=False, log=lambda s: None,
                 cache_dir=a.cache)
    return 0


def _measure(data: Path, work: Path, name: str, nproc: int, threads: int, device: str, batch: int, triplets: int,
             epochs: int) -> dict:
    from threedeg.train.launch import launch

    out = work / name
    load_before = os.getloadavg()[0]
    args = [str(data), str(out), "--cache", str(work / "cache"), "--epochs", str(epochs), "--triplets", str(triplets),
            "--batch", str(batch), "--device", device, "--threads", str(threads)]
    code = launch([str(Path(__file__).resolve()), "worker", *args], nproc, threads)
    if code != 0:
        return {"processes": nproc, "threads_per_process": threads, "error": f"exit {code} (the line above)"}
    history = json.loads((out / "config.json").read_text())["training"]["history"]
    steps = max(1, triplets // (batch * nproc))
    seconds = statistics.median(h["seconds"] for h in history[1:])
    return {"processes": nproc, "threads_per_process": threads, "device": device, "batch_per_process": batch,
            "triplets_per_epoch": steps * batch * nproc, "epoch_seconds": [h["seconds"] for h in history],
            "triplets_per_s": round(steps * batch * nproc / seconds, 2),
            "load_average_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)]}


def _ratio(a: dict, b: dict) -> float | None:
    if "triplets_per_s" not in a or "triplets_per_s" not in b:
        return None
    return round(a["triplets_per_s"] / b["triplets_per_s"], 3)


def _cuda(data: Path, work: Path, a) -> dict | None:
    import torch

    if not torch.cuda.is_available():
        return None
    gpus = torch.cuda.device_count()
    cpus = len(os.sched_getaffinity(0))
    runs = {str(n): _measure(data, work, f"cuda-{n}", n, max(1, cpus // n), "cuda", a.gpu_batch, a.gpu_triplets,
                             a.epochs) for n in range(1, gpus + 1)}
    return {"gpu": torch.cuda.get_device_name(0), "runs": runs,
            "scaling_vs_1_gpu": {n: _ratio(r, runs["1"]) for n, r in runs.items()}}


def _bench(a) -> int:
    import platform

    from threedeg.train.synthetic import make_synthetic_sequence

    with tempfile.TemporaryDirectory(prefix="bench-train-scaling-") as tmp:
        work = Path(tmp)
        data = make_synthetic_sequence(work / "tunnel", seed=0, length=60.0)
        cpu = {key: _measure(data, work, f"cpu-{key}", n, t, "cpu", 32, a.triplets, a.epochs)
               for key, n, t in (("1x1", 1, 1), ("1x2", 1, 2), ("2x1", 2, 1))}
        result = {
            "data": "threedeg.train.synthetic tunnel, 60 m, seed 0 (VLP-16, 16 x 360 images)",
            "model": "3deg-eq, default size, stage 1 from scratch",
            "machine": {"processor": platform.processor() or platform.machine(),
                        "cpus_visible": len(os.sched_getaffinity(0))},
            "cpu": {"runs": cpu,
                    "scaling_2_processes_vs_1_at_2_threads": _ratio(cpu["2x1"], cpu["1x2"]),
                    "scaling_2_processes_vs_1_process_1_thread": _ratio(cpu["2x1"], cpu["1x1"]),
                    "scaling_2_threads_vs_1_thread": _ratio(cpu["1x2"], cpu["1x1"])},
            "cuda": _cuda(data, work, a),
        }
    print(json.dumps(result, indent=2))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--epochs", type=int, default=3, help="epochs per setting (the first is left out)")
    ap.add_argument("--triplets", type=int, default=256, help="triplets per epoch on CPU")
    ap.add_argument("--gpu-batch", type=int, default=256, help="batch per process on CUDA")
    ap.add_argument("--gpu-triplets", type=int, default=16384, help="triplets per epoch on CUDA")
    sub = ap.add_subparsers(dest="cmd")
    w = sub.add_parser("worker", help="one process of a launch (the benchmark starts these itself)")
    w.add_argument("data", type=Path)
    w.add_argument("out", type=Path)
    w.add_argument("--cache", type=Path, required=True)
    for name in ("--epochs", "--triplets", "--batch", "--threads"):
        w.add_argument(name, type=int, required=True)
    w.add_argument("--device", required=True)
    a = ap.parse_args(argv)
    if a.cmd == "worker":
        return _worker(a)
    if a.epochs < 2:
        ap.error("--epochs: at least 2 (the first is left out)")
    return _bench(a)


if __name__ == "__main__":
    raise SystemExit(main())
