import os

import pytest

# Keep tests single-threaded and deterministic across machines.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory):
    """A small simulated tunnel (6 query scans with ground truth) and its place database, built once per run:
    (Sequence, database folder)."""
    from threedeg.io.sequence import Sequence
    from threedeg.pipeline import build_database
    from threedeg.sim import simulate_sequence

    root = tmp_path_factory.mktemp("tiny-world")
    seq = Sequence.open(simulate_sequence("tiny-tunnel", root / "seq", seed=5, queries=6), need_map=True)
    build_database(seq.map.xyz, seq.map_trajectory, None, lidar=seq.lidar).save(root / "db")
    return seq, root / "db"
