"""Place database: build on a simulated tunnel, save/load bit for bit, refusals with one clear line."""

import json
import subprocess
import sys

import numpy as np
import pytest

from threedeg.database import FORMAT_VERSION, PlaceDatabase, select_places
from threedeg.errors import InputError
from threedeg.pipeline import build_database


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    from threedeg.io.sequence import Sequence
    from threedeg.sim import simulate_sequence

    root = tmp_path_factory.mktemp("db")
    seq = Sequence.open(simulate_sequence("t-junction", root / "seq", seed=3, queries=2), need_map=True)
    db = build_database(seq.map.xyz, seq.map_trajectory, None, lidar=seq.lidar)
    db.save(root / "db")
    return root, seq, db


def test_build_describes_every_place(built):
    _, seq, db = built
    n = len(seq.map_trajectory)
    assert len(db) == n and db.poses.shape == (n, 4, 4)
    assert np.array_equal(db.place_ids, np.arange(n))
    assert db.q.shape[0] == n and db.q.dtype == np.float32
    assert np.allclose(np.linalg.norm(db.q, axis=1), 1.0, atol=1e-4)
    assert db.w.shape[0] == n
    assert db.classes is None or (db.classes.shape == (n, 3) and np.allclose(db.classes.sum(1), 1, atol=1e-4))
    # the registration map is the input map thinned, in the map frame
    assert 0 < len(db.map_points) < len(seq.map)
    lo, hi = seq.map.xyz.min(0) - 0.5, seq.map.xyz.max(0) + 0.5
    assert np.all((db.map_points >= lo) & (db.map_points <= hi))
    # each place's own descriptor is its nearest neighbour in the index
    d, idx = db.index.query(db.q[5], 1)
    assert idx[0] == 5 and d[0] < 1e-5


def test_round_trip_is_bit_for_bit(built, tmp_path):
    root, _, db = built
    loaded = PlaceDatabase.load(root / "db")
    for name in ("poses", "place_ids", "q", "w", "classes", "map_points", "floor_heights"):
        a, b = getattr(db, name), getattr(loaded, name)
        if a is None:
            assert b is None
            continue
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), name
    assert loaded.lidar == db.lidar
    loaded.save(tmp_path / "again")
    for f in sorted((root / "db").glob("*.npy")):
        assert f.read_bytes() == (tmp_path / "again" / f.name).read_bytes(), f.name
    assert json.loads((root / "db" / "database.json").read_text())["files"] == \
        json.loads((tmp_path / "again" / "database.json").read_text())["files"]


def test_arrays_are_plain_npy(built):
    root = built[0]
    for f in (root / "db").glob("*.npy"):
        np.load(f, allow_pickle=False)  # raises on an object array


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_refuses_another_version(built, tmp_path):
    db_dir = _copy(built[0] / "db", tmp_path / "db")
    header = json.loads((db_dir / "database.json").read_text())
    header["format_version"] = FORMAT_VERSION + 1
    (db_dir / "database.json").write_text(json.dumps(header))
    with pytest.raises(InputError, match="format version"):
        PlaceDatabase.load(db_dir)


def test_refuses_another_lidar(built):
    with pytest.raises(InputError, match="LiDAR"):
        PlaceDatabase.load(built[0] / "db", lidar="os1-64")
    assert len(PlaceDatabase.load(built[0] / "db", lidar="vlp16")) == len(built[2])


def test_refuses_changed_arrays_and_another_model(built, tmp_path):
    db_dir = _copy(built[0] / "db", tmp_path / "db")
    q = np.load(db_dir / "q.npy")
    q[0, 0] += 1.0
    np.save(db_dir / "q.npy", q)
    with pytest.raises(InputError, match="checksum"):
        PlaceDatabase.load(db_dir)
    db_dir2 = _copy(built[0] / "db", tmp_path / "db2")
    cfg = db_dir2 / "model" / "config.json"
    cfg.write_text(cfg.read_text().replace('"variant"', '"variant" ', 1))
    with pytest.raises(InputError, match="not the one"):
        PlaceDatabase.load(db_dir2)


def test_a_deferred_load_reads_the_same_arrays_and_refuses_the_same_files(built, tmp_path):
    """``load(defer=True)`` reads w in a thread beside the caller: the same bytes once done, and a changed w.npy
    raises where w is asked for (``wait_checked``, a locate) instead of at load."""
    root, seq, db = built
    deferred = PlaceDatabase.load(root / "db", defer=True)
    assert deferred.w_shape == db.w.shape
    assert deferred.wait_checked().w.dtype == db.w.dtype and deferred.w.tobytes() == db.w.tobytes()
    db_dir = _copy(root / "db", tmp_path / "db")
    w = np.load(db_dir / "w.npy")
    w[-1, 0, 0] += 1.0
    np.save(db_dir / "w.npy", w)
    with pytest.raises(InputError, match="w.npy: checksum"):
        PlaceDatabase.load(db_dir)
    changed = PlaceDatabase.load(db_dir, defer=True)  # the header alone is read at load
    with pytest.raises(InputError, match="w.npy: checksum"):
        changed.wait_checked()
    from threedeg.relocalize import Relocalizer

    with pytest.raises(InputError, match="w.npy: checksum"):
        Relocalizer(PlaceDatabase.load(db_dir, defer=True)).locate(seq.scan(0).xyz)


def test_the_floor_percentile_is_numpys(built):
    """floor_height's percentile is np.percentile's, to the bit (without np.unique's first-call import)."""
    from threedeg.database import percentile_linear

    rng = np.random.default_rng(7)
    for n in (1, 2, 3, 4, 30, 31, 97, 1000, 27001):
        for dtype in (np.float32, np.float64):
            a = (rng.normal(size=n) * rng.uniform(0.1, 50)).astype(dtype)
            for q in (0.0, 5.0, 37.5, 50.0, 95.0, 100.0):
                assert percentile_linear(a, q) == np.percentile(a, q), (n, dtype, q)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "threedeg.cli", *map(str, args)], capture_output=True, text=True)


def test_cli_bad_input_is_one_line_exit_2(built, tmp_path):
    root, seq, _ = built
    db_dir = _copy(root / "db", tmp_path / "db")
    header = json.loads((db_dir / "database.json").read_text())
    header["format_version"] = 99
    (db_dir / "database.json").write_text(json.dumps(header))
    scan = seq.scan_paths[0]
    for args in (["locate", "--db", db_dir, scan],  # another version
                 ["locate", "--db", tmp_path / "nothing", scan],  # no database
                 ["build-db", "--map", tmp_path / "none.pcd", "--trajectory", root / "seq" / "map_trajectory.tum",
                  "--out", tmp_path / "x"]):
        p = _cli(*args)
        assert p.returncode == 2, (args, p.stderr)
        assert len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr
    assert not (tmp_path / "x").exists()


def test_cli_build_db(built, tmp_path):
    root = built[0]
    p = _cli("build-db", "--map", root / "seq" / "map.pcd", "--trajectory", root / "seq" / "map_trajectory.tum",
             "--out", tmp_path / "db", "--spacing", "2")
    assert p.returncode == 0, p.stderr
    db = PlaceDatabase.load(tmp_path / "db")
    gaps = np.linalg.norm(np.diff(db.poses[:, :3, 3], axis=0), axis=1)
    assert len(db) < len(built[2]) and np.all(gaps >= 2.0 - 1e-9)
    assert not list(tmp_path.glob(".db.*"))  # no temp folder left behind


def test_select_places():
    pos = np.c_[np.arange(10) * 0.6, np.zeros(10), np.zeros(10)]
    assert list(select_places(pos, 0)) == list(range(10))
    assert list(select_places(pos, 1.0)) == [0, 2, 4, 6, 8]


def test_floor_heights_of_a_ground_robot(built):
    _, _, db = built
    h = db.floor_heights
    assert h.shape == (len(db),) and np.all(np.isfinite(h))
    # the simulated ground platform carries the LiDAR well under a metre above the drift's floor
    assert 0.2 < float(np.median(h)) < 1.2 and float(np.ptp(h)) < 0.5


def test_the_brute_force_index_answers_as_a_tree():
    """The index scans all of q: the same places at the same distances as a k-d tree, nearest first and ties by
    index, for a small database and a large one."""
    from threedeg.database import PlaceIndex

    rng = np.random.default_rng(4)
    q = rng.normal(size=(4600, 16)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[10] = q[11]  # a tie
    flat = PlaceIndex(q)
    assert flat.backend == "flat"
    small = PlaceIndex(q[:60])
    from scipy.spatial import cKDTree

    d, i = small.query(q[10], 20)
    d_ref, i_ref = cKDTree(q[:60].astype(np.float64)).query(q[10].astype(np.float64), k=20)
    assert np.allclose(d, d_ref, atol=1e-6) and set(i) == set(i_ref) and i[:2].tolist() == [10, 11]

    full = cKDTree(q.astype(np.float64), leafsize=16)
    for x in [*rng.normal(size=(20, 16)), q[10]]:
        x = (x / np.linalg.norm(x)).astype(np.float32)
        d, i = flat.query(x, 50)
        d_ref, i_ref = full.query(x.astype(np.float64), k=50)
        assert np.allclose(d, d_ref, atol=1e-6) and set(i) == set(i_ref)
        assert np.allclose(np.linalg.norm(q[i].astype(np.float64) - x, axis=1), d, atol=1e-9)
        tie = np.flatnonzero(np.diff(d) == 0)
        assert np.all(i[tie] < i[tie + 1])  # ties by index (the tree orders them as it visits them)


def test_registration_points_slab_by_slab_are_the_whole_maps_centroids(tiny_world):
    """The registration map is voxelized slab by slab along x (to bound the build's memory): the same centroids as
    small_gicp's voxel grid over the whole map, bit for bit, however many slabs."""
    import small_gicp

    from threedeg.database import registration_points

    seq, _ = tiny_world
    pts = seq.map.xyz
    whole = np.asarray(small_gicp.voxelgrid_sampling(pts.astype(np.float64), 0.4, 1).points()[:, :3], np.float32)
    for slab in (len(pts) + 1, len(pts) // 7, 5000):
        parts = registration_points(pts, 0.4, slab_points=slab)
        assert parts.shape == whole.shape
        a, b = parts[np.lexsort(parts.T[::-1])], whole[np.lexsort(whole.T[::-1])]
        assert np.array_equal(a, b), slab


def test_a_build_cut_by_worker_processes_equals_one_cut_in_this_process(tiny_world):
    """Submaps are cut in forked worker processes where the platform forks: the database is the same, array for
    array, as one cut by a single worker, and the pool is gone afterwards."""
    import multiprocessing as mp
    from dataclasses import replace

    from threedeg.database import DatabaseConfig, PlaceDatabase

    if "fork" not in mp.get_all_start_methods():
        pytest.skip("this platform does not fork")
    seq, _ = tiny_world
    cfg = DatabaseConfig()
    one = PlaceDatabase.build(seq.map.xyz, seq.map_trajectory, None, lidar=seq.lidar,
                              config=replace(cfg, partition=replace(cfg.partition, workers=1)))
    two = PlaceDatabase.build(seq.map.xyz, seq.map_trajectory, None, lidar=seq.lidar,
                              config=replace(cfg, partition=replace(cfg.partition, workers=2)))
    assert len(one) >= 16  # enough places for the process pool
    for name in ("q", "w", "classes", "floor_heights", "poses", "map_points"):
        assert np.array_equal(getattr(one, name), getattr(two, name)), name
    assert not mp.active_children()
