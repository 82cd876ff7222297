"""The paper's yaw head with and without the roll curriculum (threedeg.train.loop, yaw_curriculum_*).

    python benchmarks/bench_yaw_head.py [--data DATA] [--images 8] [--steps 1000] [--threads 2]

A fresh `3deg` network (paper defaults) is trained on the yaw loss alone, on pairs made of one range image
and a column-rolled copy of itself, so the target δθ = (k_a − k_p)·2π/W is exact and nothing but yaw is
asked. Two runs from the same initialisation and seed: rolls drawn from the whole circle from the first step
(the paper), and rolls within ±start·180° widening linearly to the whole circle over `share` of the steps
(the curriculum the training loop uses). Printed every 100 steps and at the end: the yaw loss and the mean
absolute yaw error of the batch, then the error on 128 fresh any-roll pairs of the same images (the figure
to compare; the question is whether the head can learn at all, not whether it generalises).
Images come from DATA's cached training worlds when given (a folder from `recipe data`), else from a small
simulated tunnel (threedeg.train.synthetic). With any roll the loss stays at 0.5, the head answering
(cos, sin) ≈ (0, 0) — the saddle the curriculum avoids.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from threedeg.model.config import default_net_config, default_spec
from threedeg.model.losses import yaw_loss
from threedeg.model.networks import ThreeDEG
from threedeg.train.data import load_sequence_images


def load_images(data: Path | None, n: int, seed: int) -> np.ndarray:
    spec = default_spec("vlp16")
    if data is not None:
        seq = load_sequence_images(data / "tunnel-0", spec, data / ".cache")
    else:
        from threedeg.train.synthetic import make_synthetic_sequence

        root = Path(tempfile.mkdtemp(prefix="yawhead-"))
        seq = load_sequence_images(make_synthetic_sequence(root / "tunnel", seed=3, length=60.0), spec)
    rng = np.random.default_rng(seed)
    return seq.scan_images[rng.choice(len(seq.scan_images), n, replace=False)].astype(np.float32)


def rolled_pairs(images, rng, batch: int, span: int | None):
    """Image indices, rolls (k_a, k_p) within ±span columns (None: any roll) and the batch tensors."""
    cols = images.shape[-1]
    idx = rng.integers(0, len(images), batch)
    if span is None:
        ka, kp = rng.integers(0, cols, batch), rng.integers(0, cols, batch)
    else:
        ka, kp = rng.integers(-span, span + 1, batch), rng.integers(-span, span + 1, batch)
    a = np.stack([np.roll(images[i], k, axis=1) for i, k in zip(idx, ka)])
    p = np.stack([np.roll(images[i], k, axis=1) for i, k in zip(idx, kp)])
    delta = torch.tensor((ka - kp) * 2.0 * np.pi / cols, dtype=torch.float32)
    return torch.from_numpy(a), torch.from_numpy(p), delta


def yaw_error_deg(out: torch.Tensor, delta: torch.Tensor) -> float:
    est = torch.atan2(out[:, 1], out[:, 0])
    return float(torch.rad2deg(torch.remainder(est - delta + math.pi, 2 * math.pi) - math.pi).abs().mean())


def run(images, steps: int, start: float | None, share: float, seed: int, batch: int, log) -> dict:
    torch.manual_seed(seed)
    model = ThreeDEG(default_net_config("3deg"), images.shape[1], images.shape[2])
    opt = torch.optim.Adam(list(model.descriptor.parameters()) + list(model.yaw_head.parameters()), lr=1e-3)
    rng = np.random.default_rng(seed)
    test = rolled_pairs(images, np.random.default_rng(seed + 99), 128, None)
    half = images.shape[-1] // 2
    t0 = time.perf_counter()
    for step in range(steps):
        frac = 1.0 if start is None else min(1.0, start + (1.0 - start) * step / max(1.0, share * steps))
        a, p, delta = rolled_pairs(images, rng, batch, None if frac >= 1.0 else round(frac * half))
        _, w = model.descriptor(torch.cat([a, p]))
        out = model.yaw_head(w[:batch], w[batch:])
        loss = yaw_loss(out, delta)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 100 == 0 or step == steps - 1:
            log(f"  step {step:5d}  rolls ±{frac * 180:5.1f}°  loss {loss.item():.4f}  "
                f"batch MAE {yaw_error_deg(out.detach(), delta):6.1f}°  ({time.perf_counter() - t0:.0f} s)")
    model.eval()
    with torch.no_grad():
        _, wa = model.descriptor(test[0])
        _, wp = model.descriptor(test[1])
        out = model.yaw_head(wa, wp)
    return {"loss": float(yaw_loss(out, test[2])), "mae_deg": yaw_error_deg(out, test[2]),
            "seconds": time.perf_counter() - t0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=None, help="folder of `recipe data` (uses its tunnel-0)")
    ap.add_argument("--images", type=int, default=8)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--start", type=float, default=0.1, help="curriculum: first roll range, fraction of ±180°")
    ap.add_argument("--share", type=float, default=0.54, help="curriculum: share of steps to reach any roll")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    images = load_images(a.data, a.images, a.seed)
    print(f"{len(images)} images {images.shape[1]}×{images.shape[2]}, {a.steps} steps of {a.batch} pairs, "
          f"{torch.get_num_threads()} threads")
    results = {}
    for name, start in (("any roll (paper)", None), (f"curriculum from ±{a.start * 180:.0f}°", a.start)):
        print(name)
        results[name] = run(images, a.steps, start, a.share, a.seed, a.batch, print)
    print("\nfresh pairs at any roll (128, the same for both runs):")
    for name, r in results.items():
        print(f"  {name:28s} yaw loss {r['loss']:.4f}  MAE {r['mae_deg']:6.1f}°  ({r['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
