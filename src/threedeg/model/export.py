"""Write a model folder: ONNX graphs, safetensors weights, config.json with hashes, model card.

Every ONNX graph is checked against PyTorch on random inputs (max abs difference ≤ 1e-4) before the
folder is moved into place (written to a temporary sibling, then renamed: never half-written).
"""

from __future__ import annotations

import json
import shutil
import sys
import warnings
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch.nn import functional as F

from threedeg.errors import InputError
from threedeg.io.outputs import staged_dir
from threedeg.lidar import LidarModel
from threedeg.model.config import CLASSES, FORMAT_VERSION, InputEncoding, ModelConfig, NetConfig
from threedeg.model.networks import ClassifierProbs, ThreeDEG
from threedeg.model.runtime import sha256_file
from threedeg.projection import EMPTY, RangeImageSpec

OPSET = 17
ONNX_TOLERANCE = 1e-4


class _Descriptor(torch.nn.Module):
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, image):
        return self.net(image)


class _EquivariantDescriptor(torch.nn.Module):
    """The 3deg-eq descriptor as exported: the same function as DescriptorNet.forward (checked against it on
    every export, ≤ ONNX_TOLERANCE), written in the ops onnxruntime runs fastest on one CPU thread.

    Rewrites, each measured with onnxruntime profiling on the shipped model (16 × 360, 1 thread; the
    descriptor went 1.5 → 0.9 ms, benchmarks/bench_learning.py):
    - Circular padding once, on the input image, instead of Slice + Concat + Pad before every conv. Every layer
      is column-equivariant with no column stride, so padding the input by Σ k//2 columns and running the convs
      with no column padding gives the same 360 output columns (bit-identical in practice). Zero padding of rows
      becomes the Conv's own `pads`, so the conv stack stays in onnxruntime's blocked NCHWc layout throughout
      instead of being reordered around a copy before each conv.
    - GeM's x^p as exp(p · log x): onnxruntime's Pow with a non-integer exponent is scalar std::pow
      (570 µs of the 1.5 ms), its Exp is vectorised (MLAS) and Log costs about a quarter of that Pow.
    - The azimuthal DFT as one matmul with [cos | sin] side by side instead of two.
    - Static reshapes (no Shape/Gather/Concat chains for the batch dimension).
    """

    def __init__(self, net):
        super().__init__()
        self.net = net
        convs = net.convs.convs
        self.circular = net.cfg.padding == "circular"
        self.margin = sum(c.kernel_size[1] // 2 for c in convs) if self.circular else 0
        self.features = net.cfg.fc_hidden
        with torch.no_grad():  # the conv stack's output shape, as constants (no Shape/Gather ops in the graph)
            _, c, h, _ = net.convs(torch.zeros(1, 2, net.rows, net.cols)).shape
        self.conv_features = int(c * h)
        self.spectrum = net.cfg.q_pool == "gem+spectrum"
        if self.spectrum:
            self.register_buffer("dft", torch.cat([net.dft_cos, net.dft_sin], dim=1), persistent=False)

    @staticmethod
    def supports(net) -> bool:
        """Whether the rewrite applies: no column stride anywhere (what makes one input margin exact)."""
        return net.cfg.equivariant and all(c.stride[1] == 1 and c.kernel_size[1] % 2 == 1
                                           for c in net.convs.convs)

    def forward(self, image):
        net, m = self.net, self.margin
        if m:
            image = torch.cat([image[..., -m:], image, image[..., :m]], dim=-1)
        x = net.encode(image)
        for conv, pool in zip(net.convs.convs, net.cfg.pools):
            kh, kw = conv.kernel_size
            pad_cols = 0 if self.circular else kw // 2
            x = F.relu(F.conv2d(x, conv.weight, conv.bias, stride=conv.stride, padding=(kh // 2, pad_cols)))
            if pool[0] > 1 or pool[1] > 1:
                x = F.max_pool2d(x, kernel_size=tuple(pool), stride=tuple(pool), ceil_mode=True)
        cols = F.relu(net.column_fc(x.reshape(-1, self.conv_features, net.cols)))  # (B, hidden, W)
        p = torch.clamp(net.gem_p, min=1.0)
        powered = torch.exp(torch.log(torch.clamp(cols, min=1e-6)) * p)
        pooled = torch.exp(torch.log(torch.mean(powered, dim=-1)) / p)
        if self.spectrum:
            z = cols @ self.dft  # (B, hidden, 2F): real parts, then imaginary parts
            freqs = net.cfg.spectrum_freqs
            z = (z * z).reshape(-1, self.features, 2, freqs)
            mag = torch.sqrt(z[:, :, 0] + z[:, :, 1] + 1e-12)
            pooled = torch.cat([pooled, mag.reshape(-1, self.features * freqs)], dim=1)
        q = net.q_fc(pooled)
        q = q / torch.clamp(torch.sqrt(torch.sum(q * q, dim=-1, keepdim=True)), min=1e-12)  # F.normalize's eps
        wf = net.w_fc(cols)
        wf = wf / (torch.sqrt(torch.sum(wf * wf, dim=(1, 2), keepdim=True)) + 1e-8)
        return q, wf


def _random_images(spec: RangeImageSpec, n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    img = torch.rand(n, *spec.shape, generator=g) * 30.0 + 0.5
    img[torch.rand(n, *spec.shape, generator=g) < 0.2] = EMPTY
    return img


def _check(session, feeds: dict, expected: list[np.ndarray], name: str) -> float:
    got = session.run(None, {k: v.numpy() for k, v in feeds.items()})
    diff = max(float(np.max(np.abs(g - e))) for g, e in zip(got, expected))
    if diff > ONNX_TOLERANCE:
        raise RuntimeError(f"{name}: onnxruntime differs from PyTorch by {diff:.2e} (> {ONNX_TOLERANCE})")
    return diff


def export_onnx(model: ThreeDEG, spec: RangeImageSpec, folder: Path) -> dict[str, float]:
    """Export descriptor / yaw head / classifier into `folder`; returns the max |ONNX − torch| of each."""
    import onnxruntime as ort

    with warnings.catch_warnings():
        # The TorchScript exporter is deprecated in favour of the dynamo one, which needs onnxscript.
        warnings.simplefilter("ignore")
        return _export_onnx(model, spec, folder, ort)


def _export_descriptor(net, spec: RangeImageSpec, folder: Path, ort):
    """Write folder/descriptor.onnx (3deg-eq as its faster rewrite); (max |ONNX − torch|, q, w) on random images."""
    imgs = _random_images(spec, 3)
    reference = _Descriptor(net)
    desc = _EquivariantDescriptor(net) if _EquivariantDescriptor.supports(net) else reference
    path = folder / "descriptor.onnx"
    torch.onnx.export(desc, (imgs,), str(path), input_names=["image"], output_names=["q", "w"],
                      dynamic_axes={"image": {0: "batch"}, "q": {0: "batch"}, "w": {0: "batch"}},
                      opset_version=OPSET, dynamo=False)
    with torch.no_grad():
        q, w = reference(imgs)  # the graph is checked against the training network, not the rewrite
    diff = _check(ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]),
                  {"image": imgs}, [q.numpy(), w.numpy()], path.name)
    return diff, q, w


def _export_onnx(model: ThreeDEG, spec: RangeImageSpec, folder: Path, ort) -> dict[str, float]:
    model = model.eval().cpu()
    diffs = {}
    diffs["descriptor.onnx"], q, w = _export_descriptor(model.descriptor, spec, folder, ort)
    if model.yaw_head is not None:
        path = folder / "yaw_head.onnx"
        torch.onnx.export(model.yaw_head, (w, w.flip(0)), str(path), input_names=["w_query", "w_candidate"],
                          output_names=["cos_sin"],
                          dynamic_axes={"w_query": {0: "k"}, "w_candidate": {0: "k"}, "cos_sin": {0: "k"}},
                          opset_version=OPSET, dynamo=False)
        with torch.no_grad():
            cs = model.yaw_head(w, w.flip(0))
        diffs[path.name] = _check(ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]),
                                  {"w_query": w, "w_candidate": w.flip(0)}, [cs.numpy()], path.name)
    if model.classifier is not None:
        diffs["classifier.onnx"] = _export_classifier(model.classifier, q, folder, ort)
    return diffs


def _export_classifier(classifier, q: torch.Tensor, folder: Path, ort) -> float:
    path = folder / "classifier.onnx"
    probs_net = ClassifierProbs(classifier.eval().cpu())
    torch.onnx.export(probs_net, (q,), str(path), input_names=["q"], output_names=["probs"],
                      dynamic_axes={"q": {0: "batch"}, "probs": {0: "batch"}}, opset_version=OPSET,
                      dynamo=False)
    with torch.no_grad():
        p = probs_net(q)
    return _check(ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]), {"q": q}, [p.numpy()],
                  path.name)


def export_classifier_onnx(classifier, q_dim: int, folder: Path) -> float:
    """Export classifier.onnx alone into `folder` (for a re-fitted classifier on an unchanged descriptor);
    returns its max |ONNX − torch| on random unit q (checked ≤ ONNX_TOLERANCE)."""
    import onnxruntime as ort

    q = torch.nn.functional.normalize(torch.randn(3, q_dim, generator=torch.Generator().manual_seed(0)), dim=-1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        return _export_classifier(classifier, q, Path(folder), ort)


def write_manifest(folder: Path, config: dict) -> dict:
    """Fill config['files'] with the sha256 of every file in the folder but config.json; write config.json."""
    config = dict(config)
    config["files"] = {p.name: sha256_file(p) for p in sorted(folder.iterdir())
                       if p.is_file() and p.name != "config.json"}
    (folder / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    return config


def save_model(model: ThreeDEG, mcfg: ModelConfig, out: Path, card: str = "", training: dict | None = None) -> dict:
    """Write the whole model folder at `out` (replacing it atomically). Returns config.json's content."""
    out = Path(out)
    # Sub-folders of an earlier model (training checkpoints and caches) are kept; its model files are replaced.
    with staged_dir(out, keep_subfolders=True) as tmp:
        diffs = export_onnx(model, mcfg.spec, tmp)
        save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()},
                  str(tmp / "weights.safetensors"))
        if card:
            (tmp / "MODEL_CARD.md").write_text(card)
        config = {
            "format_version": FORMAT_VERSION,
            "variant": mcfg.variant,
            "lidar": mcfg.lidar.to_dict(),
            "image": mcfg.spec.to_dict(),
            "encoding": mcfg.encoding.to_dict(),
            "net": mcfg.net.to_dict(),
            "classes": list(CLASSES),
            "onnx_max_abs_diff": diffs,
            "training": training or {},
        }
        config = write_manifest(tmp, config)
    return config


def load_model_folder(folder: Path) -> tuple[ThreeDEG, ModelConfig, dict]:
    """The trainable PyTorch model of a model folder (checked like the runtime does), for fine-tuning."""
    from threedeg.model.runtime import DescriptorModel

    rt = DescriptorModel.load(folder)  # validates the folder and the hashes
    cfg = rt.config
    if "weights.safetensors" not in cfg["files"]:
        raise InputError(f"{folder}: no weights.safetensors to fine-tune from")
    net = NetConfig.from_dict(cfg["net"])
    mcfg = ModelConfig(net, rt.spec, LidarModel.from_dict(cfg["lidar"]), InputEncoding.from_dict(cfg["encoding"]))
    model = ThreeDEG(net, rt.spec.rows, rt.spec.cols, mcfg.encoding.range_max_m)
    state = load_file(str(Path(folder) / "weights.safetensors"))
    missing, unexpected = model.load_state_dict(state, strict=False)
    if unexpected or any(not k.startswith("classifier.") for k in missing):
        raise InputError(f"{folder / 'weights.safetensors'}: weights do not fit the network in config.json")
    return model, mcfg, cfg


def reexport_descriptor(src: Path, out: Path) -> dict:
    """Copy model folder `src` to `out` with descriptor.onnx exported again from its weights.safetensors (same
    network, same weights: for a faster graph of an already trained model). Every other file (classifier.onnx,
    yaw_head.onnx, the card) is copied as it is; config.json gets the new hashes and the new ONNX-vs-PyTorch
    difference. `out` is replaced atomically. Returns the new config.json content."""
    import onnxruntime as ort

    src, out = Path(src), Path(out)
    model, mcfg, cfg = load_model_folder(src)
    model = model.eval().cpu()
    with staged_dir(out) as tmp:
        for f in src.iterdir():
            if f.is_file() and f.name in cfg["files"] and f.name != "descriptor.onnx":
                shutil.copy2(f, tmp / f.name)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            diff = _export_descriptor(model.descriptor, mcfg.spec, tmp, ort)[0]
        config = {k: v for k, v in cfg.items() if k != "files"}
        config["onnx_max_abs_diff"] = {**cfg.get("onnx_max_abs_diff", {}), "descriptor.onnx": diff}
        config = write_manifest(tmp, config)
    return config


def main(argv=None) -> int:
    """python -m threedeg.model.export reexport SRC OUT: SRC's model with descriptor.onnx exported again."""
    import argparse

    ap = argparse.ArgumentParser(description=main.__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    re_ = sub.add_parser("reexport", help="copy a model folder, exporting descriptor.onnx again from its weights")
    re_.add_argument("src", type=Path)
    re_.add_argument("out", type=Path)
    a = ap.parse_args(argv)
    try:
        config = reexport_descriptor(a.src, a.out)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{a.out}: descriptor.onnx max |ONNX − PyTorch| {config['onnx_max_abs_diff']['descriptor.onnx']:.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
