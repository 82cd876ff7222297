"""The command line: thin. It parses, calls the API, prints. Imports are lazy so `--help` is instant.

Every command's work lives in the module of its stage. Exit codes (docs/design.md): 0 done (``locate``:
localized), 1 ran but could not localize, 2 bad usage or bad input — an ``InputError`` or any ``OSError``
(the path and the problem) — as one line on stderr, 3 an internal error: one line naming a file in the temp
folder that holds the traceback. Never a traceback on the terminal.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import typer

from threedeg import __version__

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Global re-localization of a LiDAR scan in a prebuilt tunnel, mine or cave map (3DEG).")

EXIT_OK, EXIT_NOT_LOCALIZED, EXIT_BAD_INPUT, EXIT_INTERNAL_ERROR = 0, 1, 2, 3


def fail(message: str, code: int = EXIT_BAD_INPUT):
    typer.echo(f"threedeg: {message}", err=True)
    raise typer.Exit(code)


def _call(module: str, function: str, **kwargs):
    """Import a stage lazily and run it: bad input and OS errors are one line and exit 2, anything else is an
    internal error (exit 3, the traceback in a file)."""
    import importlib

    from threedeg.errors import InputError

    importlib.import_module("threedeg.io.outputs").install_signal_cleanup()  # SIGTERM unwinds: temps removed
    stdout, sys.stdout = sys.stdout, _NamedStdout(sys.stdout)
    try:
        try:
            fn = getattr(importlib.import_module(module), function)
        except ImportError as exc:
            if exc.name and not exc.name.startswith("threedeg"):
                fail(f"a dependency is missing: {exc.name} (install the extra that provides it)")
            raise
        code = fn(**kwargs)
        # A full disk or a closed pipe behind stdout shows here, inside the guard, not at interpreter exit.
        sys.stdout.flush()
    except (typer.Exit, typer.Abort):
        raise
    except InputError as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        fail("interrupted", 130)
    except OSError as exc:
        if exc.filename == STDOUT_NAME:
            _silence(stdout)
        fail(_os_error_line(exc))
    except Exception as exc:
        try:
            stdout.flush()
        except OSError:
            _silence(stdout)
        fail(_internal_error_line(exc), EXIT_INTERNAL_ERROR)
    finally:
        sys.stdout = stdout
    raise typer.Exit(code or 0)


STDOUT_NAME = "standard output"


class _NamedStdout:
    """sys.stdout while a command runs: an OSError of a write or flush (which carries no file name) is
    re-raised naming standard output, so that ``locate > /dev/full`` says what is full."""

    def __init__(self, stream):
        self._stream = stream

    def write(self, text):
        try:
            return self._stream.write(text)
        except OSError as exc:
            raise OSError(exc.errno, exc.strerror or str(exc), STDOUT_NAME) from None

    def flush(self):
        try:
            self._stream.flush()
        except OSError as exc:
            raise OSError(exc.errno, exc.strerror or str(exc), STDOUT_NAME) from None

    def __getattr__(self, name):
        return getattr(self._stream, name)


def _os_error_line(exc: OSError) -> str:
    """``PATH: problem`` (``PATH → PATH2: problem`` for a rename) of an OSError."""
    problem = " ".join((exc.strerror or str(exc) or type(exc).__name__).split())
    names = [n if isinstance(n, str) else os.fsdecode(n) if isinstance(n, bytes) else str(n)
             for n in (exc.filename, exc.filename2) if n is not None]
    return f"{' → '.join(names)}: {problem}" if names else problem


def _silence(stream) -> None:
    """After stdout failed, point its descriptor at /dev/null: the interpreter's own flush at exit would
    otherwise print a second error (and exit 120)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, stream.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass  # stdout without a descriptor (a test runner's buffer) has nothing to flush at exit


def _internal_error_line(exc: BaseException) -> str:
    """Write the traceback to a new file in the temp folder; the line says what happened and where it is."""
    import platform
    import tempfile
    import time
    import traceback

    what = " ".join(f"{type(exc).__name__}: {exc}".split())
    what = what if len(what) <= 200 else what[:197] + "..."
    try:
        fd, name = tempfile.mkstemp(prefix=f"threedeg-crash-{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}-",
                                    suffix=".txt")
        with os.fdopen(fd, "w", encoding="utf-8", errors="replace") as f:
            f.write(f"threedeg {__version__}, Python {platform.python_version()}, {platform.platform()}\n")
            f.write(f"command: {' '.join(sys.argv)}\n\n")
            f.write("".join(traceback.format_exception(exc)))
    except OSError as write_exc:
        return f"internal error: {what} (the details could not be written: {write_exc.strerror or write_exc})"
    return f"internal error: {what}, details in {name}"


def _version(value: bool):
    if value:
        typer.echo(f"threedeg {__version__}")
        raise typer.Exit()


@app.callback()
def main_callback(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                               help="Print the version and exit.")):
    pass


CONFIG_OPTION = typer.Option(None, "--config", help="Settings file (YAML, the layout `threedeg config` prints).")
RERUN_OPTION = typer.Option(None, "--rerun", help="Write a Rerun recording (.rrd): map, scan at the estimate, "
                            "candidates, answers (needs the 'viz' extra).")
RERUN_SPAWN_OPTION = typer.Option(False, "--rerun-spawn", help="Open the Rerun viewer and stream to it (a display).")


@app.command()
def config():
    """Print the full default settings as YAML (edit a copy and pass it with --config)."""
    _call("threedeg.config", "cmd_config")


@app.command()
def simulate(
    world: str = typer.Argument(
        ..., help="Built-in preset (tunnel, mine, mine-large, corridor, crosscuts, tiny-tunnel, t-junction, winding), "
        "a mesh file (.stl .obj .ply .dae), a point map (.pcd) or a folder of cave tiles."
    ),
    out: Path = typer.Option(..., "--out", help="Sequence folder to write."),
    seed: int = typer.Option(0, help="Random seed; the same seed gives the same files."),
    lidar: str = typer.Option("vlp16", help="LiDAR preset name or a LiDAR JSON/YAML file."),
    platform: str = typer.Option("ground", help="ground or aerial."),
    spacing: float = typer.Option(1.0, help="Metres between map-trajectory poses (submap centres)."),
    preview: Path | None = typer.Option(None, help="Write a top-down PNG of map, trajectories and labels."),
    scale: float | None = typer.Option(None, help="Mesh scale to metres (meshes only)."),
    up_axis: str | None = typer.Option(None, "--up-axis", help="Mesh up axis: z (default) or y."),
    map_style: str = typer.Option("default", "--map-style",
                                  help="How the map is made: default, voxel-centroid (FAST-LIO / LIO-SAM map "
                                       "saving), slam (drifting poses, motion blur) or scanned (a .pcd's own "
                                       "points; a mesh's surface sampled as a survey scan)."),
    map_voxel: float | None = typer.Option(None, "--map-voxel",
                                           help="Map voxel size, m (default 0.1; voxel-centroid and slam 0.2); "
                                                "scanned meshes: point spacing (0.08)."),
    drift: float | None = typer.Option(None, help="slam: largest translation drift per metre travelled (0.03)."),
    drift_deg: float | None = typer.Option(None, "--drift-deg", help="slam: largest yaw drift, ° per metre (0.1)."),
    blur: float | None = typer.Option(None, help="slam: share of each sweep's motion left as blur (0.5)."),
    ghosts: float = typer.Option(0.0, help="People and vehicles in the map (not the queries), per 100 m of route."),
    unmapped: float = typer.Option(0.0, help="Patches missing from the map, per 100 m of route."),
    query_offset_m: float | None = typer.Option(None, "--query-offset-m",
                                                help="Queries up to this far off the mapping route, at random yaw, "
                                                     "instead of along query traversals."),
    queries: int | None = typer.Option(None, help="Number of query scans (default: from the route's length)."),
):
    """Make a simulated sequence folder: map, map trajectory, query scans with ground truth, labels."""
    _call("threedeg.sim.command", "cmd_simulate", world=world, out=out, seed=seed, lidar=lidar,
          platform=platform, spacing=spacing, preview=preview, scale=scale, up_axis=up_axis, map_style=map_style,
          map_voxel=map_voxel, drift=drift, drift_deg=drift_deg, blur=blur, ghosts=ghosts, unmapped=unmapped,
          query_offset_m=query_offset_m, queries=queries)


@app.command()
def train(
    dirs: list[Path] = typer.Argument(..., help="Sequence folders to train on."),
    out: Path = typer.Option(..., "--out", help="Model folder to write (weights + ONNX + config)."),
    variant: str = typer.Option("3deg-eq", help="oreos, 3deg or 3deg-eq (the shipped model's)."),
    init: str | None = typer.Option(None, help="Fine-tune from a model folder, or 'default' for the shipped one."),
    epochs: int | None = typer.Option(None, help="Stage-1 epochs (default from the config)."),
    epochs_stage2: int | None = typer.Option(None, "--epochs-stage2",
                                             help="Stage-2 epochs, with the classifier (default from the config)."),
    triplets: int | None = typer.Option(None, "--triplets",
                                        help="Triplets per epoch, shared out among the --nproc processes "
                                             "(default from the config)."),
    val: list[Path] = typer.Option([], "--val", help="Held-out sequence folders for validation."),
    device: str = typer.Option("auto", help="cpu, cuda or auto."),
    seed: int = typer.Option(0),
    resume: bool = typer.Option(False, help="Resume from the checkpoint in --out."),
    classifier_only: bool = typer.Option(False, "--classifier-only",
                                         help="Re-fit only the classifier of the --init model on its frozen q "
                                              "(seconds; descriptor unchanged)."),
    no_return_prob: float = typer.Option(0.0, "--no-return-prob",
                                         help="Share of training scans given blocks of no return (holes; the "
                                              "shipped model's last fine-tune used 0.5)."),
    nproc: int = typer.Option(1, "--nproc", help="Training processes (torchrun, DDP): one per GPU on CUDA, on CPU "
                                                  "they share the cores (1 to 64)."),
    threads: int | None = typer.Option(None, "--threads",
                                       help="CPU threads of each process (default: the cores / --nproc)."),
):
    """Train the descriptor network (needs the 'train' extra: PyTorch)."""
    _call("threedeg.train.command", "cmd_train", dirs=dirs, out=out, variant=variant, init=init,
          epochs=epochs, val=val, device=device, seed=seed, resume=resume, classifier_only=classifier_only,
          no_return_prob=no_return_prob, nproc=nproc, threads=threads, epochs_stage2=epochs_stage2,
          triplets=triplets)


@app.command("build-db")
def build_db(
    map: Path = typer.Option(..., "--map", help="Map point cloud (PCD/PLY/BIN/NPY)."),
    trajectory: Path = typer.Option(..., "--trajectory", help="Trajectory the map was built along (TUM/KITTI)."),
    out: Path = typer.Option(..., "--out", help="Database folder to write."),
    model: Path | None = typer.Option(None, help="Model folder (default: the shipped model)."),
    lidar: str | None = typer.Option(None, help="Sensor of the scans to locate (preset or file)."),
    spacing: float | None = typer.Option(None, help="Keep trajectory poses at least this far apart "
                                         "(default: the settings' build.spacing_m, 0: all)."),
    config: Path | None = CONFIG_OPTION,
):
    """Partition the map at the trajectory poses and build the place database."""
    _call("threedeg.pipeline", "cmd_build_db", map=map, trajectory=trajectory, out=out, model=model,
          lidar=lidar, spacing=spacing, config=config)


@app.command()
def locate(
    scan: Path = typer.Argument(..., help="Scan in the sensor frame (PCD/PLY/BIN/NPY)."),
    db: Path = typer.Option(..., "--db", help="Database folder."),
    top_k: int = typer.Option(10, "--top-k", help="Candidates to retrieve and verify."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object (docs/design.md, 'locate --json')."),
    config: Path | None = CONFIG_OPTION,
    rerun: Path | None = RERUN_OPTION,
    rerun_spawn: bool = RERUN_SPAWN_OPTION,
):
    """Locate one scan in the map without an initial guess. Exit 0 localized, 1 not localized."""
    _call("threedeg.relocalize", "cmd_locate", scan=scan, db=db, top_k=top_k, json_out=json_out, config=config,
          rerun=rerun, rerun_spawn=rerun_spawn)


@app.command()
def run(
    source: Path = typer.Argument(..., help="A folder of scans, or a ROS bag."),
    db: Path = typer.Option(..., "--db", help="Database folder."),
    trigger: str = typer.Option("junction", help="junction or always."),
    out: Path | None = typer.Option(None, "--out", help="JSON Lines output (default: stdout)."),
    top_k: int = typer.Option(10, "--top-k"),
    lidar_topic: str | None = typer.Option(None, "--lidar-topic", help="PointCloud2 topic (bags)."),
    config: Path | None = CONFIG_OPTION,
    rerun: Path | None = RERUN_OPTION,
    rerun_spawn: bool = RERUN_SPAWN_OPTION,
):
    """Run over a stream of scans; re-localize when the trigger fires."""
    _call("threedeg.trigger", "cmd_run", source=source, db=db, trigger=trigger, out=out, top_k=top_k,
          lidar_topic=lidar_topic, config=config, rerun=rerun, rerun_spawn=rerun_spawn)


@app.command()
def ros2(
    db: Path = typer.Option(..., "--db", help="Database folder."),
    domain_id: int | None = typer.Option(None, "--domain-id", help="DDS domain (default: ROS_DOMAIN_ID, else 0)."),
    points: str = typer.Option("/points", "--points", help="PointCloud2 topic (best effort, keep last 1)."),
    pose_topic: str = typer.Option("/initialpose", "--pose-topic",
                                   help="PoseWithCovarianceStamped out (reliable, volatile, depth 10)."),
    status_topic: str = typer.Option("/threedeg/status", "--status-topic", help="std_msgs/String JSON per attempt."),
    lost_topic: str = typer.Option("/threedeg/tracking_lost", "--lost-topic",
                                   help="std_msgs/Bool: true re-localizes (until one succeeds)."),
    request_topic: str = typer.Option("/threedeg/relocalize", "--request-topic",
                                      help="std_msgs/Empty: one re-localization on the next scan."),
    trigger: str = typer.Option("junction", help="always, junction (as `run`) or request (only when asked)."),
    frame_id: str = typer.Option("map", "--frame-id", help="header.frame_id of the poses."),
    lidar: str | None = typer.Option(None, help="The robot's LiDAR (preset or file) when not the database's."),
    top_k: int = typer.Option(10, "--top-k"),
    config: Path | None = CONFIG_OPTION,
    rerun: Path | None = RERUN_OPTION,
    rerun_spawn: bool = RERUN_SPAWN_OPTION,
):
    """A resident ROS 2 node over DDS (needs the 'ros2' extra): PointCloud2 in, poses and status out."""
    _call("threedeg.ros2.node", "cmd_ros2", db=db, domain_id=domain_id, points=points, pose_topic=pose_topic,
          status_topic=status_topic, lost_topic=lost_topic, request_topic=request_topic, trigger=trigger,
          frame_id=frame_id, lidar=lidar, top_k=top_k, config=config, rerun=rerun, rerun_spawn=rerun_spawn)


@app.command()
def evaluate(
    dirs: list[Path] = typer.Argument(..., help="Sequence folder(s) with ground truth."),
    db: Path = typer.Option(..., "--db", help="Database folder."),
    json_out: bool = typer.Option(False, "--json", help="Print the figures as JSON."),
    report: Path | None = typer.Option(None, help="Write a Markdown report with plots here."),
    top_k: int = typer.Option(25, "--top-k"),
    config: Path | None = CONFIG_OPTION,
):
    """Recall@k, yaw and pose errors, success rate, classifier recall and latency on a sequence."""
    _call("threedeg.evaluate.command", "cmd_evaluate", dirs=dirs, db=db, json_out=json_out, report=report,
          top_k=top_k, config=config)


@app.command("import")
def import_(
    bag: Path = typer.Argument(..., help="ROS 1 .bag, ROS 2 folder (sqlite3/mcap), a KITTI folder, or a folder "
                               "of scans with a .tum file."),
    out: Path = typer.Option(..., "--out", help="Sequence folder to write (new, empty, or an earlier import)."),
    lidar_topic: str | None = typer.Option(None, "--lidar-topic",
                                           help="PointCloud2 topic (default: the bag's only one)."),
    pose_topic: str | None = typer.Option(None, "--pose-topic",
                                          help="Odometry/PoseStamped topic, or /tf[:PARENT:CHILD] for TF frames."),
    map: Path | None = typer.Option(None, "--map", help="Your map (default: the scans accumulated along the poses)."),
    labels: Path | None = typer.Option(None, "--labels",
                                       help="scan,label CSV (default: derived from the trajectory's topology)."),
    lidar: str | None = typer.Option(None, "--lidar", help="LiDAR preset or file (default: detected from the scans)."),
):
    """Turn a bag or a dataset folder into a sequence folder."""
    _call("threedeg.io.importer", "cmd_import", bag=bag, out=out, lidar_topic=lidar_topic,
          pose_topic=pose_topic, map=map, labels=labels, lidar=lidar)


@app.command()
def demo(
    out: Path = typer.Option(Path("threedeg-demo"), "--out", help="Folder for the demo's files and PNG."),
):
    """End to end on a built-in world with the shipped model: prints a table and writes a PNG."""
    _call("threedeg.demo", "cmd_demo", out=out)


def main():
    try:
        app()
    except OSError as exc:  # outside a command: --help or --version written to a full disk or a closed pipe
        if exc.filename is None:
            exc.filename = STDOUT_NAME
        _silence(sys.stdout)
        typer.echo(f"threedeg: {_os_error_line(exc)}", err=True)
        sys.exit(EXIT_BAD_INPUT)


if __name__ == "__main__":
    main()
