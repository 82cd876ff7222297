"""Blocks of no return (threedeg.train.augment): where they go, what they leave alone, and how the sampler and the
classifier re-fit use them."""

from dataclasses import replace

import numpy as np

from threedeg.projection import EMPTY
from threedeg.train.augment import NoReturnConfig, punch_no_return, punch_some


def test_blocks_are_no_return_and_the_rest_is_untouched():
    image = np.full((16, 90), 7.5, np.float32)
    image[3, 10] = EMPTY  # an existing dropout stays one
    cfg = NoReturnConfig()
    for seed in range(50):
        out = punch_no_return(image, np.random.default_rng(seed), cfg)
        assert out.shape == image.shape and out.dtype == np.float32
        holed = out == EMPTY
        assert np.all(out[~holed] == image[~holed]) and holed[3, 10]
        cols = np.nonzero(holed.any(axis=0))[0]
        # 1–3 blocks of 2–15 columns (2.2–17 % of 90), each at least 3 rows (20 % of 16) high.
        assert 2 <= len(cols) <= 3 * 15, len(cols)
        assert holed.sum(axis=0).max() >= 3
    assert np.all(image[image != EMPTY] == 7.5)  # the input is never written


def test_blocks_wrap_around_in_azimuth():
    image = np.full((4, 20), 3.0, np.float32)
    cfg = NoReturnConfig(blocks=(1, 1), width_frac=(0.5, 0.5), height_frac=(1.0, 1.0))
    wrapped = 0
    for seed in range(40):
        holed = punch_no_return(image, np.random.default_rng(seed), cfg) == EMPTY
        cols = np.nonzero(holed.all(axis=0))[0]
        assert len(cols) == 10  # one block of half the columns, all rows
        wrapped += bool(holed[0, 0] and holed[0, -1])
    assert wrapped > 0  # some blocks cross column 0 and go on at the other end


def test_probability_zero_draws_nothing_and_one_holes_every_image():
    images = np.full((5, 16, 90), 4.0, np.float32)
    rng, ref = np.random.default_rng(3), np.random.default_rng(3)
    assert punch_some(images, rng, 0.0) is images
    assert rng.random() == ref.random()  # the stream of an old training is unchanged
    out = punch_some(images, np.random.default_rng(3), 1.0)
    assert all((out[i] == EMPTY).any() for i in range(len(out))) and not (images == EMPTY).any()


def test_the_sampler_holes_anchors_only(tmp_path):
    from threedeg.model.config import default_spec
    from threedeg.train.data import load_sequence_images
    from threedeg.train.sampling import SamplingConfig, TripletPool
    from threedeg.train.synthetic import make_synthetic_sequence

    images = load_sequence_images(make_synthetic_sequence(tmp_path / "seq", seed=3, length=30.0),
                                  default_spec("vlp16", 90))
    plain = TripletPool([images], SamplingConfig(yaw_augment=False))
    holed = TripletPool([images], replace(plain.config, no_return_prob=1.0))
    slots = np.arange(12)
    a = plain.sample(np.random.default_rng(0), slots, hard=False)
    b = holed.sample(np.random.default_rng(0), slots, hard=False)
    assert np.array_equal(a.positive, b.positive) and np.array_equal(a.negative, b.negative)
    assert np.array_equal(a.delta_theta, b.delta_theta)
    gained = (b.anchor == EMPTY) & (a.anchor != EMPTY)
    assert all(gained[i].any() for i in range(len(slots)))
    assert np.all(b.anchor[~gained] == a.anchor[~gained])
