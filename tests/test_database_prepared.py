"""What a database stores of its prepared map (normals, near-map grids): round trip, fallback, refusals."""

import json
import shutil
import threading

import numpy as np
import pytest
import small_gicp

from threedeg.config import Settings
from threedeg.database import PlaceDatabase
from threedeg.errors import InputError
from threedeg.geometry import pose_error, yaw_pose
from threedeg.refine import NearMapGrid, PreparedMap, prepare_scan, refine
from threedeg.relocalize import Relocalizer


def _prepared_files(db_dir):
    return sorted(p.name for p in db_dir.glob("*.npy")
                  if p.name == "map_normals.npy" or p.name.startswith("near_grid_"))


def _same_grid(a: NearMapGrid, b: NearMapGrid) -> bool:
    ma, fa = a.stored()
    mb, fb = b.stored()
    return fa == fb and ma.dtype == mb.dtype and np.array_equal(ma, mb)


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def _edit_header(db_dir, edit):
    header = json.loads((db_dir / "database.json").read_text())
    edit(header)
    (db_dir / "database.json").write_text(json.dumps(header))


def test_build_stores_normals_and_the_grids_a_relocalizer_asks(tiny_world):
    _, db_dir = tiny_world
    assert _prepared_files(db_dir) == ["map_normals.npy", "near_grid_0.npy", "near_grid_1.npy", "near_grid_2.npy"]
    db = PlaceDatabase.load(db_dir)
    s = Settings()
    keys = {g.key for g in db.stored_preparation["near_grids"]}
    assert keys == {NearMapGrid.key_of(s.search.prescore_m, False), NearMapGrid.key_of(s.search.prescore_m, True),
                    NearMapGrid.key_of(s.verification.inlier_m, True)}


def test_stored_grids_and_normals_equal_fresh_ones(tiny_world):
    _, db_dir = tiny_world
    db = PlaceDatabase.load(db_dir)
    stored = db.stored_preparation
    fresh = PreparedMap(db.map_points, db.config.refine, downsampled=True)
    assert stored["normals"].dtype == np.float64
    assert np.array_equal(stored["normals"], fresh.normals)
    for grid in stored["near_grids"]:
        assert _same_grid(grid, NearMapGrid(db.map_points, grid.radius_m, grid.cover))
    # the prepared map takes them as they are, and answers as a fresh one does
    prepared = db.prepared_map
    assert prepared.normals is stored["normals"]
    assert all(prepared.near_grid(g.radius_m, g.cover) is g for g in stored["near_grids"])
    assert not prepared.registration_ready  # its covariances wait for a registration that needs them
    assert np.array_equal(np.asarray(prepared.prepare_registration().cloud.covs()), np.asarray(fresh.cloud.covs()))
    assert np.array_equal(prepared.points, np.asarray(fresh.cloud.points())[:, :3])


def test_sparse_grid_round_trips(tiny_world, monkeypatch):
    _, db_dir = tiny_world
    db = PlaceDatabase.load(db_dir)
    monkeypatch.setattr(NearMapGrid, "dense_limit_cells", 0)  # sorted keys instead of bits
    grid = NearMapGrid(db.map_points, 1.0)
    assert not grid.dense
    marks, frame = grid.stored()
    low, high = db.map_points.min(0).astype(np.float64), db.map_points.max(0).astype(np.float64)
    again = NearMapGrid.from_stored(marks, frame, low, high)
    probe = db.map_points[::7] + np.float32(0.3)
    assert np.array_equal(again.contains(probe), grid.contains(probe))


def test_database_without_them_gives_the_same_answer(tiny_world, tmp_path):
    seq, db_dir = tiny_world
    bare = _copy(db_dir, tmp_path / "bare")
    for name in _prepared_files(bare):
        (bare / name).unlink()
    stripped = _copy(db_dir, tmp_path / "stripped")  # as an older build wrote it: nothing listed either
    for name in _prepared_files(stripped):
        (stripped / name).unlink()

    def strip(header):
        header.pop("prepared")
        header["files"] = {k: v for k, v in header["files"].items()
                           if k != "map_normals.npy" and not k.startswith("near_grid_")}
    _edit_header(stripped, strip)
    results = []
    for folder in (db_dir, bare, stripped):
        db = PlaceDatabase.load(folder)
        assert (folder == db_dir) == bool(db.stored_preparation.get("near_grids"))
        reloc = Relocalizer(db)
        results.append([reloc.locate(seq.scan(i).xyz) for i in range(2)])
    for with_files, without in zip(results[0], results[1]):
        assert with_files.success == without.success and with_files.fitness == without.fitness
        assert with_files.pose is None or np.array_equal(with_files.pose, without.pose)
    for a, b in zip(results[0], results[2]):
        assert a.fitness == b.fitness and (a.pose is None or np.array_equal(a.pose, b.pose))


def test_grid_for_other_settings_is_not_used(tiny_world):
    _, db_dir = tiny_world
    db = PlaceDatabase.load(db_dir)
    stored = {g.key: g for g in db.stored_preparation["near_grids"]}
    s = Settings()
    other = s.replace(search={"prescore_m": s.search.prescore_m + 0.5})
    reloc = Relocalizer(db, other)
    grid = reloc.prepared.near_grid(other.search.prescore_m)
    assert grid.radius_m == pytest.approx(s.search.prescore_m + 0.5)
    assert all(grid is not g for g in stored.values())
    assert _same_grid(grid, NearMapGrid(db.map_points, other.search.prescore_m))
    # the one the settings do ask (verification's) is the stored one
    assert reloc.prepared.near_grid(s.verification.inlier_m, cover=True) is \
        stored[NearMapGrid.key_of(s.verification.inlier_m, True)]


def test_normals_of_another_neighbourhood_are_not_used(tiny_world, tmp_path):
    _, db_dir = tiny_world
    other = _copy(db_dir, tmp_path / "other")
    _edit_header(other, lambda h: h["prepared"].update(covariance_neighbors=h["prepared"]["covariance_neighbors"] + 5))
    db = PlaceDatabase.load(other)
    assert db.prepared_map.normals is not db.stored_preparation.get("normals")
    assert np.array_equal(db.prepared_map.normals,
                          PreparedMap(db.map_points, db.config.refine, downsampled=True).normals)


def test_loaded_database_saved_again_keeps_them(tiny_world, tmp_path):
    _, db_dir = tiny_world
    PlaceDatabase.load(db_dir).save(tmp_path / "again")
    for name in _prepared_files(db_dir):
        assert (db_dir / name).read_bytes() == (tmp_path / "again" / name).read_bytes(), name


@pytest.mark.parametrize("damage", ["grid_of_other_map", "bits_cut_short", "normals_not_unit", "frame_type",
                                    "file_outside"])
def test_damaged_preparation_is_one_clear_line(tiny_world, tmp_path, damage):
    from threedeg.model.runtime import sha256_file

    _, db_dir = tiny_world
    bad = _copy(db_dir, tmp_path / "bad")
    header = json.loads((bad / "database.json").read_text())
    grid = header["prepared"]["near_grids"][0]
    if damage == "grid_of_other_map":
        grid["lo"] = [v - 1 for v in grid["lo"]]
    elif damage == "bits_cut_short":
        np.save(bad / grid["file"], np.load(bad / grid["file"])[:-1])
    elif damage == "normals_not_unit":
        np.save(bad / "map_normals.npy", 2.0 * np.load(bad / "map_normals.npy"))
    elif damage == "frame_type":
        grid["cover"] = "yes"
    else:
        grid["file"] = "../poses.npy"
    for name in _prepared_files(bad):
        header["files"][name] = sha256_file(bad / name)
    (bad / "database.json").write_text(json.dumps(header))
    with pytest.raises(InputError) as err:
        PlaceDatabase.load(bad)
    assert "\n" not in str(err.value)


def test_voxel_maps_built_in_the_background_are_whole(tiny_world):
    _, db_dir = tiny_world
    db = PlaceDatabase.load(db_dir)
    prepared = db.prepared_map
    worker = prepared.prepare_voxelmaps(background=True)
    assert isinstance(worker, threading.Thread)
    # a query asking meanwhile gets a finished map (built by itself or waited for), never a half-built one
    sizes = {r: prepared.voxelmap(r).size() for r in prepared.config.vgicp_resolutions_m}
    worker.join()
    for r, size in sizes.items():
        vm = prepared.voxelmap(r)
        assert vm.size() == size
        fresh = small_gicp.GaussianVoxelMap(r)
        fresh.insert(prepared.cloud)
        assert fresh.size() == size


def _seed(truth, dx=0.8, yaw_deg=4.0):
    seed = truth @ yaw_pose(np.radians(yaw_deg))
    seed[0, 3] += dx
    return seed


def _short_reach(db):
    from dataclasses import replace

    # Scans cut at 6 m and a short travel: a region then holds a part of the tiny tunnel, as a 40 m scan's does
    # of a mine's map.
    return replace(db.config.refine, scan_max_range_m=6.0, region_travel_m=2.0)


def test_a_regional_target_registers_as_the_whole_map(tiny_world):
    seq, db_dir = tiny_world
    db = PlaceDatabase.load(db_dir)
    cfg, normals = _short_reach(db), db.stored_preparation["normals"]
    cold = PreparedMap(db.map_points, cfg, downsampled=True, normals=normals)
    whole = PreparedMap(db.map_points, cfg, downsampled=True, normals=normals)
    whole.prepare_registration()
    for k, truth in enumerate(seq.scan_poses.poses):
        scan = prepare_scan(seq.scan(k).xyz, cfg)
        a = refine(cold, scan, _seed(truth), 0.0, cfg)
        b = refine(whole, scan, _seed(truth), 0.0, cfg)
        assert np.array_equal(a.pose, b.pose) and a.verification == b.verification
        dt, dr = pose_error(a.pose, truth)
        assert dt < 0.2 and dr < 2.0, (dt, dr)  # (6 m of tunnel pins it less than the gates ask: not judged)
        if k == 0:  # the first from a region of the map, not the whole map's covariances
            assert not cold.registration_ready and len(cold._regions) == 1
            assert cold._regions[0].cloud.size() < len(db.map_points) / 2


def test_a_pose_that_leaves_its_region_is_registered_against_the_whole_map(tiny_world):
    from dataclasses import replace

    seq, db_dir = tiny_world
    db = PlaceDatabase.load(db_dir)
    cfg = replace(_short_reach(db), region_travel_m=0.0)  # any move of the pose leaves the region
    cold = PreparedMap(db.map_points, cfg, downsampled=True, normals=db.stored_preparation["normals"])
    whole = PreparedMap(db.map_points, cfg, downsampled=True)
    truth = seq.scan_poses.poses[0]
    scan = prepare_scan(seq.scan(0).xyz, cfg)
    a, b = refine(cold, scan, _seed(truth), 0.0, cfg), refine(whole, scan, _seed(truth), 0.0, cfg)
    assert cold.registration_ready
    assert np.array_equal(a.pose, b.pose) and a.verification == b.verification


def test_regions_stop_once_they_would_hold_the_budgeted_share_of_the_map(tiny_world):
    _, db_dir = tiny_world
    db = PlaceDatabase.load(db_dir)
    cfg = _short_reach(db)
    cold = PreparedMap(db.map_points, cfg, downsampled=True, normals=db.stored_preparation["normals"])
    reach = 6.0
    centres = db.poses[:, :3, 3]
    for c in centres[:: max(1, len(centres) // 40)]:
        target = cold.target(c, reach)
        assert target.covers(c, reach)
        if cold.registration_ready:
            break
    assert cold.registration_ready and cold.target(centres[0], reach).centre is None
    assert cold._region_points <= cfg.region_budget * len(db.map_points)
