"""Image augmentation besides the yaw roll: blocks of no return.

A range image has contiguous regions without returns where nothing lies within range or nothing reflects: a
drift open beyond the sensor's range, a shaft, a wet or dark face, dust, a mast hiding a sector — and, in
simulation, the holes of a scanned mesh (the GM-KUM mine mesh has them at its bends: 82 % of its turn scans
have more than 5 % of their columns without returns in four or more rows, against 0 % of the procedural
worlds' scans). Our procedural worlds are closed, so without this augmentation the only no-return regions a
network trains on are the gaps between cave tiles, in worlds whose scans are mostly junctions, and the
classifier called GM-KUM's holed bend a junction. On frozen q of a model trained on the `winding` worlds,
held-out classifier macro recall went 0.850 → 0.884 with one holed copy of each training image in the
classifier's data (3 head seeds; GM-KUM 0.53 → 0.63); training the descriptor with holed anchors too
(SamplingConfig.no_return_prob 0.5) gave the shipped model (its card).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from threedeg.projection import EMPTY


@dataclass(frozen=True)
class NoReturnConfig:
    blocks: tuple[int, int] = (1, 3)  # blocks per image, inclusive
    width_frac: tuple[float, float] = (0.022, 0.17)  # of the columns: 8°–60° of azimuth
    height_frac: tuple[float, float] = (0.2, 1.0)  # of the rows
    from_top_prob: float = 0.6  # a block starts at the top row (roof, open drift ahead) this often

    def to_dict(self) -> dict:
        return asdict(self)


def punch_no_return(image: np.ndarray, rng: np.random.Generator, config: NoReturnConfig = NoReturnConfig()
                    ) -> np.ndarray:
    """A copy of a (rows, cols) range image with a few blocks set to no return (EMPTY); the blocks wrap
    around in azimuth."""
    out = np.array(image, dtype=np.float32, copy=True)
    rows, cols = out.shape
    for _ in range(int(rng.integers(config.blocks[0], config.blocks[1] + 1))):
        width = max(1, round(cols * float(rng.uniform(*config.width_frac))))
        height = max(1, min(rows, round(rows * float(rng.uniform(*config.height_frac)))))
        top = 0 if rng.random() < config.from_top_prob else int(rng.integers(0, rows - height + 1))
        columns = (int(rng.integers(0, cols)) + np.arange(width)) % cols
        out[top:top + height, columns] = EMPTY
    return out


def punch_some(images: np.ndarray, rng: np.random.Generator, prob: float,
               config: NoReturnConfig = NoReturnConfig()) -> np.ndarray:
    """(B, rows, cols) images, each holed with probability `prob` (0 draws nothing: the stream is unchanged)."""
    if prob <= 0.0:
        return images
    hit = rng.random(len(images)) < prob
    if not hit.any():
        return images
    out = np.array(images, copy=True)
    for i in np.nonzero(hit)[0]:
        out[i] = punch_no_return(out[i], rng, config)
    return out
