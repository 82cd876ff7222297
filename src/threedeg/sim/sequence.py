"""A whole simulated sequence (docs/design.md, "Sequence folder"): a SLAM-like map, its trajectory, query
traversals, labels.

The map is built the way a SLAM map is: scans ray-cast along a mapping traversal that covers every drift,
moved into the map frame with (optionally) slightly wrong poses, accumulated and voxel-filtered (centroid
per voxel). The map trajectory holds a mapping pose every ``spacing`` m of new ground (the database
places; a place already covered on the way back from a dead end is not repeated). Query traversals go
again, at other lateral offsets, in reverse, and on the other platform; their scans are the queries
(``scans/`` + ``scans.tum``), labelled from the topology. Everything derives from the seed: the same seed
gives byte-identical files.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from threedeg import __version__
from threedeg.errors import InputError
from threedeg.geometry import thin_by_distance
from threedeg.io.outputs import check_output_dir, staged_dir
from threedeg.io.sequence import write_sequence
from threedeg.labels import CLASSES
from threedeg.lidar import LidarModel, resolve_lidar
from threedeg.sim.labels import LabelConfig, label_positions
from threedeg.sim.raycast import NoiseConfig, Raycaster, ScanFarm, scan_rng
from threedeg.sim.slam_map import VoxelMap, perturb_pose
from threedeg.sim.trajectory import PLATFORMS, coverage_route, poses_along, resolve_platform, sample_route
from threedeg.sim.worlds import WORLD_PRESETS, World, load_world

GENERATOR = f"threedeg.sim {__version__}"


@dataclass(frozen=True)
class QueryTraversal:
    name: str
    reverse: bool
    offset_frac: float  # constant lateral offset, fraction of the free half width (sign: left of travel)
    other_platform: bool


@dataclass(frozen=True)
class SequenceConfig:
    map_scan_step_m: float | None = None  # None: the preset's (1 m for most)
    query_step_m: float | None = None
    map_voxel_m: float = 0.1
    map_pose_noise_m: float = 0.01  # σ of the per-scan position error of the "SLAM" poses
    map_pose_noise_deg: float = 0.05
    map_wander_frac: float = 0.25
    query_wander_frac: float = 0.2
    queries: tuple[QueryTraversal, ...] = (
        QueryTraversal("reverse-offset", True, 0.45, False),
        QueryTraversal("other-platform", False, -0.4, True),
    )
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    labels: LabelConfig = field(default_factory=LabelConfig)
    # Processes that cast scans (each with its own Embree scene); 0: two for long sequences on a machine with
    # two or more cores, else one. The files do not depend on it.
    workers: int = 0
    batch: int = 8  # scans per Embree call
    max_route_m: float | None = None  # mesh worlds: the world's own default


def _floor_function(raycaster: Raycaster):
    """floor_z(xy, z_hint): the floor under each point, ray-cast down from 1 m above the hint."""

    def floor_z(xy: np.ndarray, z_hint: np.ndarray) -> np.ndarray:
        origins = np.column_stack([xy, z_hint + 1.0])
        dirs = np.tile([0.0, 0.0, -1.0], (len(xy), 1))
        dist, _ = raycaster.cast(origins, dirs)
        ok = dist < 3.0
        return np.where(ok, z_hint + 1.0 - np.where(ok, dist, 0.0), z_hint)

    return floor_z


def _roof_function(raycaster: Raycaster):
    """roof_z(xy, z_floor): the first surface above each point (inf where none), cast from 0.3 m up."""

    def roof_z(xy: np.ndarray, z_floor: np.ndarray) -> np.ndarray:
        origins = np.column_stack([xy, z_floor + 0.3])
        dist, _ = raycaster.cast(origins, np.tile([0.0, 0.0, 1.0], (len(xy), 1)))
        return z_floor + 0.3 + dist

    return roof_z


def _progress(enabled: bool, total: int, description: str):
    if not enabled:
        return None
    from rich.progress import Progress

    prog = Progress(transient=True)
    prog.start()
    task = prog.add_task(description, total=total)
    return prog, task


def _check_options(spacing: float, queries: int | None, query_offset_m: float | None = None) -> None:
    if not (np.isfinite(spacing) and spacing > 0):
        raise InputError(f"--spacing must be a positive number of metres (got {spacing})")
    if queries is not None and queries < 1:  # a sequence folder holds at least one scan
        raise InputError(f"queries must be ≥ 1 (got {queries})")
    if query_offset_m is not None and not (np.isfinite(query_offset_m) and 0 <= query_offset_m <= 20):
        raise InputError(f"--query-offset-m must be 0–20 m (got {query_offset_m})")


@dataclass
class _Terrain:
    """What the trajectories are drawn on: the world, its ray caster, floor and roof heights, the mapping route."""

    world: World
    raycaster: Raycaster
    floor_z: object
    roof_z: object
    legs: list
    route: object  # trajectory.PathSamples along the legs
    route_len: float


def _apply_map_style(map_style, config: SequenceConfig):
    """(the map style, or None for the default accumulation; the sequence config it implies)."""
    if map_style is None:
        return None, config
    from threedeg.sim.map_styles import resolve_map_style

    style = resolve_map_style(map_style)
    if style.is_default:  # today's accumulation, at another voxel size if one was given
        if style.voxel_m is not None:
            config = replace(config, map_voxel_m=style.voxel_m)
        return None, config
    return style, replace(config, map_scan_step_m=style.step)


def _query_poses(terrain: _Terrain, plat, other, streams, config: SequenceConfig, queries: int | None,
                 query_offset_m: float | None, query_step: float, seed: int, place_poses: np.ndarray,
                 t_next: float):
    """Poses and times of the query scans, and how each traversal was made (meta.json's "queries")."""
    world, route_len = terrain.world, terrain.route_len
    n_trav = len(config.queries) if query_offset_m is None else 0
    # Asked for a number of queries: shared out over the traversals, each spread along the whole route.
    shares = (None if queries is None or not n_trav
              else [queries // n_trav + (i < queries % n_trav) for i in range(n_trav)])
    q_poses, q_times, q_meta = [], [], []
    n_done = 0
    if query_offset_m is not None:
        from threedeg.sim.map_styles import offset_query_poses

        n_q = queries if queries is not None else max(1, int(2 * route_len / query_step))
        T, t, off = offset_query_poses(terrain.raycaster, terrain.route, plat, np.random.default_rng(
            np.random.SeedSequence([seed, 6])), n_q, float(query_offset_m), place_poses, t_next)
        q_meta.append({"name": "offset", "platform": plat.name, "max_offset_m": float(query_offset_m),
                       "first_scan": 0, "scans": len(T), "off_trajectory_m": np.round(off, 3).tolist()})
        q_poses.append(T)
        q_times.append(t)
    for qi, spec in enumerate(config.queries[:n_trav]):
        if shares is not None and shares[qi] == 0:
            continue
        step = query_step if shares is None else max(0.2, route_len / (shares[qi] + 1))
        rng_q = streams[3 + qi % 4]
        start_off = float(rng_q.uniform(0.2, 0.8)) * step
        # Shifted along the route by a fraction of a step, so that queries fall between places.
        samples = _shift_samples(sample_route(world.graph, terrain.legs, step), start_off)
        pq = other if spec.other_platform else plat
        T, t = poses_along(samples, pq, rng_q, spec.offset_frac, config.query_wander_frac, terrain.floor_z,
                           reverse=spec.reverse, t0=t_next, roof_z=terrain.roof_z)
        if shares is not None:
            T, t = T[:shares[qi]], t[:shares[qi]]
        q_meta.append({"name": spec.name, "platform": pq.name, "reverse": spec.reverse,
                       "offset_frac": spec.offset_frac, "first_scan": n_done, "scans": len(T),
                       "step_m": round(step, 4)})
        q_poses.append(T)
        q_times.append(t)
        n_done += len(T)
        if len(t):
            t_next = float(t[-1]) + 10.0
    scan_poses = np.concatenate(q_poses) if q_poses else np.zeros((0, 4, 4))
    scan_times = np.concatenate(q_times) if q_times else np.zeros(0)
    return scan_poses, scan_times, q_meta


def _render_map(style, terrain: _Terrain, farm, map_poses, map_t, seed: int, config: SequenceConfig,
                map_noise: NoiseConfig, chunk: int, bar):
    """The map cloud (the mapping scans accumulated at their SLAM-perturbed poses, or the style's own map), the
    style's notes and its drift (None: the map is in the true frame)."""
    if style is not None:
        from threedeg.sim.map_styles import build_styled_map, drift_of

        drift = drift_of(style, seed, map_poses)
        advance = None if bar is None else (lambda n: bar[0].advance(bar[1], n))
        map_cloud, style_info = build_styled_map(style, terrain.world, farm, map_poses, map_t, seed, terrain.floor_z,
                                                 terrain.route_len,
                                                 (config.map_pose_noise_m, config.map_pose_noise_deg), advance)
        return map_cloud, style_info, drift
    vmap = VoxelMap(config.map_voxel_m)
    for start in range(0, len(map_poses), chunk):
        idx = range(start, min(start + chunk, len(map_poses)))
        scans = farm.scans(map_poses[idx.start:idx.stop], [(seed, 1, i) for i in idx], map_noise)
        for i, sc in zip(idx, scans):
            T_slam = perturb_pose(map_poses[i], scan_rng(seed, 2, i), config.map_pose_noise_m,
                                  config.map_pose_noise_deg)
            vmap.add(sc.xyz.astype(np.float64) @ T_slam[:3, :3].T + T_slam[:3, 3], sc.fields["intensity"])
        if bar is not None:
            bar[0].advance(bar[1], len(idx))
    return vmap.cloud(), {}, None


def _render_queries(farm, scan_poses: np.ndarray, seed: int, chunk: int, bar) -> list:
    scans = []
    for start in range(0, len(scan_poses), chunk):
        idx = range(start, min(start + chunk, len(scan_poses)))
        scans += farm.scans(scan_poses[idx.start:idx.stop], [(seed, 3, i) for i in idx])
        if bar is not None:
            bar[0].advance(bar[1], len(idx))
    return scans


def _sequence_meta(world: World, seed: int, lid: LidarModel, plat, other, spacing: float, config: SequenceConfig,
                   map_cloud, n_map_scans: int, map_step: float, n_places: int, route_len: float, q_meta, labels,
                   style, style_info) -> dict:
    meta = {
        "world": world.name, "world_kind": world.kind, "seed": int(seed), "lidar": lid.to_dict(),
        "platform": plat.name, "generator": GENERATOR, "spacing_m": float(spacing),
        "label_thresholds": config.labels.to_dict(), "noise": config.noise.to_dict(),
        "platforms": {p.name: p.to_dict() for p in (plat, other)},
        "map": {"voxel_m": config.map_voxel_m, "points": len(map_cloud), "scans": n_map_scans,
                "scan_step_m": round(map_step, 4), "places": n_places,
                "pose_noise_m": config.map_pose_noise_m, "pose_noise_deg": config.map_pose_noise_deg,
                "route_length_m": round(route_len, 2)},
        "queries": q_meta, "label_counts": {k: labels.count(k) for k in CLASSES},
        "world_info": world.info,
    }
    if style is not None:
        meta["map"].update(voxel_m=style.voxel, style={**style.to_dict(), **style_info})
    return meta


def simulate_world(world: World, out: Path, *, seed: int = 0, lidar: str | LidarModel = "vlp16",
                   platform: str = "ground", spacing: float = 1.0, preview: Path | None = None,
                   queries: int | None = None, progress: bool = False,
                   config: SequenceConfig = SequenceConfig(), map_style=None,
                   query_offset_m: float | None = None) -> Path:
    """``map_style`` (a name or ``map_styles.MapStyle``; None: default) picks how the map is made and
    ``query_offset_m`` places the queries up to that far off the mapping route at random yaw instead of along
    query traversals (threedeg.sim.map_styles)."""
    lid = resolve_lidar(lidar)
    plat = resolve_platform(platform)
    other = PLATFORMS["aerial" if plat.name == "ground" else "ground"]
    _check_options(spacing, queries, query_offset_m)
    _check_out(Path(out))
    style, config = _apply_map_style(map_style, config)
    preset = WORLD_PRESETS.get(world.name) if world.kind == "preset" else None
    map_step = config.map_scan_step_m or (preset.map_scan_step_m if preset else 1.0)
    query_step = config.query_step_m or (preset.query_step_m if preset else 2.0)
    # Mapping scans at a step that divides the place spacing, so that every place is a mapping pose.
    per_place = max(1, int(np.ceil(spacing / map_step - 1e-9)))
    map_step = spacing / per_place
    streams = [np.random.default_rng(s) for s in np.random.SeedSequence([seed, 2]).spawn(8)]
    map_noise = NoiseConfig(**{**config.noise.__dict__, "dust_fraction": (0.0, 0.0)})  # SLAM drops dust

    raycaster = Raycaster(world.mesh, threads=1)
    farm = None
    try:
        floor_z = _floor_function(raycaster)
        roof_z = _roof_function(raycaster)
        legs = coverage_route(world.graph, max_length_m=config.max_route_m or world.max_route_m)
        route = sample_route(world.graph, legs, map_step)
        if len(route.s) < 2:
            raise InputError(f"{world.name}: the drift graph is too short for a trajectory")
        terrain = _Terrain(world, raycaster, floor_z, roof_z, legs, route, float(route.s[-1]))
        map_poses, map_t = poses_along(route, plat, streams[0], 0.0, config.map_wander_frac, floor_z,
                                       roof_z=roof_z)
        places = np.arange(0, len(map_poses), per_place)
        places = places[thin_by_distance(map_poses[places, :3, 3], 0.5 * spacing, from_every_kept=True)]
        # Query traversals: poses first (cheap), scans after the map.
        scan_poses, scan_times, q_meta = _query_poses(terrain, plat, other, streams, config, queries, query_offset_m,
                                                      query_step, seed, map_poses[places], float(map_t[-1]) + 10.0)
        n_scans = len(map_poses) + len(scan_poses)
        workers = config.workers or (min(2, os.cpu_count() or 1) if n_scans > 300 else 1)
        bar = _progress(progress, n_scans, f"simulating {world.name}")
        farm = ScanFarm(world.mesh, lid, config.noise, albedo_seed=seed, workers=workers, batch=config.batch)
        chunk = max(config.batch * workers * 4, 32)
        map_cloud, style_info, drift = _render_map(style, terrain, farm, map_poses, map_t, seed, config, map_noise,
                                                   chunk, bar)
        scans = _render_queries(farm, scan_poses, seed, chunk, bar)
        if bar is not None:
            bar[0].stop()
    finally:
        raycaster.close()
        if farm is not None:
            farm.close()
    labels = label_positions(world.graph, scan_poses[:, :3, 3], config.labels)
    place_labels = label_positions(world.graph, map_poses[places, :3, 3], config.labels)
    place_poses, truth_files = map_poses[places], None
    if drift is not None:  # written in the drifted map's frame, as the SLAM has them; the truth beside
        truth_files = {"map_trajectory_truth.tum": (place_poses, map_t[places]),
                       "scans_truth.tum": (scan_poses, scan_times)}
        place_poses, scan_poses = drift.apply(place_poses), drift.apply(scan_poses)
    meta = _sequence_meta(world, seed, lid, plat, other, spacing, config, map_cloud, len(map_poses), map_step,
                          len(places), terrain.route_len, q_meta, labels, style, style_info)
    _write_atomically(out, map_cloud, place_poses, map_t[places], scans, scan_poses, scan_times,
                      labels, place_labels, meta, preview, world, truth_files)
    return Path(out)


def _shift_samples(samples, offset: float):
    """The same samples moved ``offset`` m further along the route (positions interpolated)."""
    from threedeg.sim.trajectory import PathSamples

    s = samples.s
    keep = s + offset <= s[-1]  # samples pushed past the route's end are dropped, not piled up there
    if keep.sum() < 2:
        return samples
    q = s[keep] + offset
    xyz = np.column_stack([np.interp(q, s, samples.xyz[:, k]) for k in range(3)])
    head = np.unwrap(samples.heading)
    return PathSamples(xyz, np.interp(q, s, head), q, samples.leg[keep], np.interp(q, s, samples.width),
                       np.interp(q, s, samples.grade))


def _check_out(out: Path) -> None:
    """The output may be new, an empty folder or an earlier simulated sequence folder (replaced); nothing else."""
    check_output_dir(out, "simulate")


def _write_atomically(out: Path, map_cloud, map_poses, map_times, scans, scan_poses, scan_times, labels,
                      place_labels, meta, preview, world, extra_trajectories: dict | None = None) -> None:
    out = Path(out)
    _check_out(out)
    with staged_dir(out) as tmp:
        write_sequence(tmp, map_cloud, map_poses, scans, scan_poses, labels, meta,
                       map_timestamps=map_times, scan_timestamps=scan_times)
        (tmp / "map_labels.csv").write_text(
            "place,label\n" + "".join(f"{i},{lab}\n" for i, lab in enumerate(place_labels)))
        for name, (poses, times) in (extra_trajectories or {}).items():
            from threedeg.io.trajectory import write_tum

            write_tum(tmp / name, poses, times)
        if preview is not None:
            from threedeg.sim.preview import draw_preview

            target = Path(preview).resolve()
            if target.is_relative_to(out.resolve()):  # a preview inside the output folder goes in with it
                target = tmp / target.relative_to(out.resolve())
            draw_preview(target, map_cloud.xyz, map_poses, scan_poses, labels, world.graph,
                         title=f"{meta['world']} (seed {meta['seed']})")


def simulate_sequence(world: str | Path, out: Path, *, seed: int = 0, lidar: str | LidarModel = "vlp16",
                      platform: str = "ground", spacing: float = 1.0, scale: float | None = None,
                      up_axis: str | None = None, preview: Path | None = None, queries: int | None = None,
                      progress: bool = False, config: SequenceConfig = SequenceConfig(), map_style=None,
                      query_offset_m: float | None = None) -> Path:
    """Simulate a sequence folder from a preset name or a mesh/point-map file (see the module docstring;
    ``map_style`` and ``query_offset_m``: threedeg.sim.map_styles)."""
    resolve_lidar(lidar)  # fail on bad options before building a world
    resolve_platform(platform)
    _check_options(spacing, queries, query_offset_m)
    _check_out(Path(out))
    if map_style is not None:
        from threedeg.sim.map_styles import resolve_map_style

        map_style = resolve_map_style(map_style)
    w = load_world(world, seed=seed, scale=scale, up_axis=up_axis)
    return simulate_world(w, Path(out), seed=seed, lidar=lidar, platform=platform, spacing=spacing,
                          preview=preview, queries=queries, progress=progress, config=config, map_style=map_style,
                          query_offset_m=query_offset_m)
