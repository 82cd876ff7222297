"""Map partitioning: a submap of a known box corridor, seen from a pose, matches the analytic surface."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from threedeg.geometry import transform_points, yaw_pose
from threedeg.lidar import resolve_lidar
from threedeg.partition import MapPartitioner, PartitionConfig, voxel_downsample
from threedeg.projection import RangeImageSpec, project

HALF_WIDTH, HEIGHT, LENGTH = 2.5, 4.0, 120.0


def box_corridor_map(spacing=0.05, seed=0):
    """Points on the four walls of a straight corridor along x: |y| = 2.5, z ∈ {0, 4}."""
    rng = np.random.default_rng(seed)
    nx = int(LENGTH / spacing)
    x = np.linspace(-LENGTH / 2, LENGTH / 2, nx)
    ys = np.arange(-HALF_WIDTH, HALF_WIDTH, spacing)
    zs = np.arange(0, HEIGHT, spacing)
    walls = []
    for y0 in (-HALF_WIDTH, HALF_WIDTH):
        X, Z = np.meshgrid(x, zs)
        walls.append(np.column_stack([X.ravel(), np.full(X.size, y0), Z.ravel()]))
    for z0 in (0.0, HEIGHT):
        X, Y = np.meshgrid(x, ys)
        walls.append(np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, z0)]))
    pts = np.concatenate(walls)
    return (pts + rng.uniform(-spacing / 4, spacing / 4, pts.shape)).astype(np.float32)


def analytic_range(directions_map, origin):
    """Distance along each unit ray from origin to the first corridor wall."""
    d = directions_map
    with np.errstate(divide="ignore", invalid="ignore"):
        ty = np.where(d[:, 1] > 0, (HALF_WIDTH - origin[1]) / d[:, 1], (-HALF_WIDTH - origin[1]) / d[:, 1])
        tz = np.where(d[:, 2] > 0, (HEIGHT - origin[2]) / d[:, 2], (0.0 - origin[2]) / d[:, 2])
    ty[~np.isfinite(ty) | (ty <= 0)] = np.inf
    tz[~np.isfinite(tz) | (tz <= 0)] = np.inf
    return np.minimum(ty, tz)


def test_submap_matches_analytic_visible_surface():
    lidar = resolve_lidar("vlp16")
    pose = yaw_pose(np.radians(30.0), (3.0, 0.4, 0.6))
    part = MapPartitioner(box_corridor_map(), lidar, PartitionConfig(radius_m=30.0))
    sub = part.submap(pose)
    assert len(sub) > 3000

    # Every kept point is on the corridor's surface (in the map frame), and within the crop radius.
    back = transform_points(pose, sub.astype(np.float64))
    on_wall = np.minimum.reduce([np.abs(np.abs(back[:, 1]) - HALF_WIDTH), np.abs(back[:, 2]),
                                 np.abs(back[:, 2] - HEIGHT)])
    # Map points lie on the walls (±1.25 cm jitter); near the sensor a point is also copied into the
    # neighbouring 1° columns it stands for (at its own range), which may leave the wall by up to about one
    # map spacing (6 cm here, the median distance to the 4th neighbour) on walls seen at a slant.
    assert np.percentile(on_wall, 95) < 0.05 and np.max(on_wall) < 0.08
    assert np.max(np.linalg.norm(sub, axis=1)) <= 30.0 + 1e-3

    # Its beam image agrees with the analytic ranges at the pixel centres.
    spec = RangeImageSpec.beams(lidar, 360)
    image = project(sub, spec)
    pitch = np.radians(spec.row_pitch_deg())[:, None]
    yaw = spec.col_yaw_rad()[None, :]
    dirs_local = np.stack(np.broadcast_arrays(np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw),
                                              np.sin(pitch)), -1).reshape(-1, 3)
    truth = analytic_range(dirs_local @ pose[:3, :3].T, pose[:3, 3]).reshape(spec.shape)
    visible = truth < 25.0  # well inside the crop radius
    filled = image > 0
    # Within 5 m the map's 5 cm points are sparser in angle than the 1° test pixels; beyond, no holes.
    assert filled[truth < 5.0].mean() > 0.9, "the submap should cover the near surface"
    assert filled[(truth >= 5.0) & visible].mean() > 0.98, "the submap should cover the visible surface"
    assert not filled[truth > 35.0].any(), "nothing beyond the crop radius"
    rel = np.abs(image - truth)[visible & filled] / truth[visible & filled]
    # A pixel is 1°–2° wide: on grazing walls the nearest point in it can be a few % nearer than the centre ray.
    assert np.median(rel) < 0.02 and np.percentile(rel, 95) < 0.10


def test_occluded_points_are_removed():
    """A wall across the corridor hides what lies behind it."""
    lidar = resolve_lidar("vlp16")
    corridor = box_corridor_map()
    ys, zs = np.meshgrid(np.arange(-2.5, 2.5, 0.05), np.arange(0, 4, 0.05))
    blocker = np.column_stack([np.full(ys.size, 10.0), ys.ravel(), zs.ravel()]).astype(np.float32)
    part = MapPartitioner(np.concatenate([corridor, blocker]), lidar, PartitionConfig(radius_m=30.0))
    sub = part.submap(yaw_pose(0.0, (0.0, 0.0, 1.5)))
    # Surfaces within a voxel or two behind the wall can show through its gaps (the map is thinned to
    # 0.16 m at 10–20 m); what lies further behind must be gone.
    beyond = sub[sub[:, 0] > 11.0]
    assert len(beyond) < 0.01 * len(sub)
    assert np.any(np.abs(sub[:, 0] - 10.0) < 0.05)


def test_positions_only_trajectory_uses_map_axes():
    lidar = resolve_lidar("vlp16")
    part = MapPartitioner(box_corridor_map(), lidar, PartitionConfig(radius_m=20.0))
    T = np.eye(4)
    T[:3, 3] = (5.0, 0.0, 0.6)
    sub = part.submap(T)
    # With R = I the corridor stays along the local x axis: walls at y = ±2.5 m.
    side = sub[np.abs(sub[:, 2] - 1.4) < 1.0]
    off = np.abs(np.abs(side[:, 1]) - 2.5)
    assert np.percentile(off, 95) < 0.05 and np.max(off) < 0.08


# ---------------------------------------------------------------------------------------------------------------
# The fast path against a plain reference. The shipped model was trained on these submaps: a faster partitioner
# must cut the very same points. The reference below crops by brute force (every point of the level, one distance
# each) and runs the visibility with the projection module's own functions on the whole crop.

def _reference_voxel_downsample(points, voxel):
    """One point (the first) per voxel, with np.unique on the full map: no nesting of levels."""
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    _, first = np.unique((keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2], return_index=True)
    return points[np.sort(first)]


def _reference_submap(map_points, lidar, config, pose):
    from scipy.spatial import cKDTree

    from threedeg.geometry import to_local
    from threedeg.projection import pixel_coordinates

    pts = np.asarray(map_points, dtype=np.float32)[:, :3]
    probe = pts[np.random.default_rng(0).choice(len(pts), min(2000, len(pts)), replace=False)]
    native = float(np.median(cKDTree(pts).query(probe, k=5)[0][:, 4]))
    centre = pose[:3, 3].astype(np.float32)
    parts, voxels, inner = [], [], 0.0
    for outer, voxel in config.levels:
        outer = min(outer, config.radius_m)
        if outer <= inner:
            break
        level = _reference_voxel_downsample(pts, voxel)
        # Storage order of a level: by cell of the crop grid (cell max(1, outer / 2)), map order within a cell.
        cell = max(1.0, outer / 2)
        keys = np.floor(level / cell).astype(np.int64)
        keys -= keys.min(axis=0)
        dims = keys.max(axis=0) + 1
        level = level[np.argsort((keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2], kind="stable")]
        d2 = np.sum((level - centre) ** 2, axis=1)
        crop = level[(d2 >= inner * inner) & (d2 < outer * outer)]
        parts.append(crop)
        voxels.append(np.full(len(crop), max(voxel, native), dtype=np.float32))
        inner = outer
    local = to_local(pose.astype(np.float32), np.concatenate(parts))
    voxel = np.concatenate(voxels)
    spec = RangeImageSpec.beams(lidar, config.visibility_cols)
    spec = RangeImageSpec(spec.rows, spec.cols, spec.fov_down_deg, spec.fov_up_deg, lidar.range_min_m,
                          min(lidar.range_max_m, config.radius_m), spec.row_elevations_deg)
    v, u, r, inside, pitch = pixel_coordinates(local, spec, return_pitch=True)
    beams = lidar.beam_elevations_deg()
    half = 0.5 * float(np.min(np.diff(beams)))
    gap = np.abs(pitch - np.asarray(spec.row_elevations_deg)[v])
    with np.errstate(divide="ignore"):
        spread = np.degrees(0.5 * voxel / np.maximum(r, 1e-3))
    ok = np.nonzero(inside & (gap <= np.clip(spread, config.band_deg, half)))[0]
    # Gap filling: every point, then its copies turned by ±1, ±2, … columns (up to its reach).
    col = 2.0 * np.pi / spec.cols
    with np.errstate(divide="ignore"):
        reach = np.ceil((voxel[ok] / np.maximum(np.hypot(local[ok, 0], local[ok, 1]), 1e-3) / col - 1.0) / 2.0)
    reach = np.clip(reach.astype(np.int64), 0, 8)
    src, shift = [ok], [np.zeros(len(ok), np.int64)]
    for j in range(1, int(reach.max(initial=0)) + 1):
        for sign in (-1, 1):
            src.append(ok[reach >= j])
            shift.append(np.full(int((reach >= j).sum()), sign * j, np.int64))
    src, shift = np.concatenate(src), np.concatenate(shift)
    flat = v[src] * spec.cols + (u[src] - shift) % spec.cols
    # Nearest entry per pixel, the first in entry order among equally near ones: one lexicographic sort.
    order = np.lexsort((np.arange(len(src)), r[src], flat))
    first = order[np.r_[True, flat[order][1:] != flat[order][:-1]]]
    win = np.sort(first)
    out = local[src[win]].copy()
    a = shift[win] * (2.0 * np.pi / spec.cols)
    c, s = np.cos(a).astype(np.float32), np.sin(a).astype(np.float32)
    turned = shift[win] != 0
    p = out[turned]
    out[turned] = np.column_stack([c[turned] * p[:, 0] - s[turned] * p[:, 1],
                                   s[turned] * p[:, 0] + c[turned] * p[:, 1], p[:, 2]])
    return out


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory):
    from threedeg.io.sequence import Sequence
    from threedeg.sim import simulate_sequence

    seq = Sequence.open(simulate_sequence("tiny-tunnel", tmp_path_factory.mktemp("tiny") / "seq", seed=5,
                                          queries=2), need_map=True)
    return seq.map.xyz, seq.map_trajectory.poses, seq.lidar


@pytest.mark.parametrize("config", [
    PartitionConfig(workers=1),  # the shipped levels: 0.05 m, then 0.08 → 0.16 → 0.32 m (nested)
    PartitionConfig(radius_m=25.0, levels=((8.0, 0.1), (16.0, 0.2), (float("inf"), 0.3)), visibility_cols=720,
                    workers=1),
], ids=["shipped", "other-levels"])
def test_fast_submaps_equal_the_plain_reference(tiny_world, config):
    from threedeg.projection import project

    map_points, poses, lidar = tiny_world
    part = MapPartitioner(map_points, lidar, config)
    picks = poses[np.linspace(0, len(poses) - 1, 6).astype(int)].copy()
    # Also a pose with roll and pitch (a drone, a ramp), away from the trajectory's own axes.
    tilted = picks[2].copy()
    tilted[:3, :3] = tilted[:3, :3] @ Rotation.from_euler("xyz", (7.0, -11.0, 23.0), degrees=True).as_matrix()
    tilted[:3, 3] += (0.3, -0.2, 0.4)
    spec = RangeImageSpec.beams(lidar, 360)
    for pose in [*picks, tilted]:
        fast, ref = part.submap(pose), _reference_submap(map_points, lidar, config, pose)
        assert len(fast) > 1000
        # Exactly the same points, in the same order (so even ties for a pixel go the same way).
        assert fast.dtype == ref.dtype == np.float32 and np.array_equal(fast, ref)
        assert np.array_equal(project(fast, spec), project(ref, spec))


def test_nested_levels_thin_like_the_whole_map(tiny_world):
    """Thinning 0.16 m voxels from the 0.08 m level gives what thinning the whole map gives (and so on)."""
    from threedeg.partition import _nested

    pts = np.asarray(tiny_world[0], dtype=np.float32)
    assert _nested(0.16, 0.08) and _nested(0.32, 0.08) and _nested(0.1, 0.1)
    assert not _nested(0.08, 0.05) and not _nested(0.3, 0.1) and not _nested(0.08, 0.16)
    fine = voxel_downsample(pts, 0.08)
    assert np.array_equal(fine, _reference_voxel_downsample(pts, 0.08))
    for coarse in (0.16, 0.32, 0.64):
        assert np.array_equal(voxel_downsample(fine, coarse), _reference_voxel_downsample(pts, coarse))


def test_cell_ball_equals_brute_force(tiny_world):
    from threedeg.partition import CellIndex

    pts = np.asarray(tiny_world[0], dtype=np.float32)
    cells = CellIndex(pts, 2.5)
    rng = np.random.default_rng(3)
    for centre in pts[rng.choice(len(pts), 5)] + rng.normal(0, 1, (5, 3)):
        got = cells.ball(centre, 3.0, 7.0)
        d = np.linalg.norm(pts - centre.astype(np.float32), axis=1)
        want = pts[(d >= 3.0) & (d < 7.0)]
        assert len(got) == len(want) > 0
        assert np.array_equal(got[np.lexsort(got.T)], want[np.lexsort(want.T)])
    assert len(cells.ball(pts.max(axis=0) + 100.0, 0.0, 5.0)) == 0


def test_cell_ball_on_a_wide_wall_equals_brute_force():
    """A map thin in x and wide in y, z: the cells within reach in x are most of the map, so the crop lists the
    cube's cells instead; both ways keep exactly the brute-force shell."""
    from threedeg.partition import CellIndex

    rng = np.random.default_rng(4)
    wall = np.column_stack([rng.uniform(0, 0.5, 60_000), rng.uniform(-50, 50, 60_000),
                            rng.uniform(-50, 50, 60_000)]).astype(np.float32)
    cells = CellIndex(wall, 2.5)
    for centre in ((0.2, 3.0, -4.0), (1.0, -48.0, 49.0), (0.0, 10.0, 10.0)):
        centre = np.asarray(centre)
        for inner, outer in ((0.0, 5.0), (4.0, 9.0)):
            got = cells.ball(centre, inner, outer)
            d = np.linalg.norm(wall - centre.astype(np.float32), axis=1)
            want = wall[(d >= inner) & (d < outer)]
            assert len(got) == len(want) > 0
            assert np.array_equal(got[np.lexsort(got.T)], want[np.lexsort(want.T)])


def test_pipelined_build_keeps_place_order(tiny_world):
    """The database build cuts on worker threads while it describes: each place still gets its own submap's
    descriptor and floor height, in trajectory order, whatever the number of workers and the batch size."""
    from threedeg.clean import CleaningConfig
    from threedeg.database import DatabaseConfig, PlaceDatabase, floor_height, load_model
    from threedeg.io.trajectory import Trajectory

    map_points, poses, lidar = tiny_world
    poses = poses[:37]  # more than two batches of 16, the last one short
    traj = Trajectory(poses, np.arange(len(poses), dtype=float))
    model = load_model(None)
    part = MapPartitioner(map_points, lidar)
    subs = [part.submap(p) for p in poses]
    want = model.describe(np.stack([model.image(s) for s in subs]))
    for workers, batch in ((1, 16), (3, 5)):
        config = DatabaseConfig(partition=PartitionConfig(workers=workers), batch_size=batch,
                                cleaning=CleaningConfig(haze=False))  # the raw map's submaps, as above
        db = PlaceDatabase.build(map_points, traj, model, lidar=lidar, config=config)
        assert np.array_equal(db.q, want.q) and np.array_equal(db.w, want.w)
        assert np.array_equal(db.floor_heights, np.array([floor_height(s) for s in subs], np.float32),
                              equal_nan=True)
