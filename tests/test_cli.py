"""The command line: help for every command, and bad input as one line on stderr with exit code 2."""

import subprocess
import sys

import numpy as np
import pytest

from threedeg import __version__
from threedeg.io import write_points, write_tum

COMMANDS = ["simulate", "train", "build-db", "locate", "run", "evaluate", "import", "demo"]


def threedeg(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "threedeg.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=120)


def test_version_and_help():
    r = threedeg("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"threedeg {__version__}"
    r = threedeg("--help")
    assert r.returncode == 0
    for name in COMMANDS:
        assert name in r.stdout
        assert threedeg(name, "--help").returncode == 0


@pytest.fixture()
def bad_files(tmp_path):
    write_points(tmp_path / "m.pcd", np.random.default_rng(0).uniform(0, 10, (1000, 3)).astype(np.float32))
    data = (tmp_path / "m.pcd").read_bytes()
    (tmp_path / "truncated.pcd").write_bytes(data[: len(data) // 2])
    (tmp_path / "lying.pcd").write_bytes(data.replace(b"POINTS 1000", b"POINTS 5000"))
    (tmp_path / "garbage.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 10\n")
    write_points(tmp_path / "empty.pcd", np.zeros((0, 3), np.float32))
    write_tum(tmp_path / "t.tum", np.tile(np.eye(4), (3, 1, 1)))
    (tmp_path / "bad.tum").write_text("0 1 2 3 0 0 0 1\n0 1 2 3 0 0 1\n")
    return tmp_path


@pytest.mark.parametrize("map_name,traj_name,problem", [
    ("truncated.pcd", "t.tum", "truncated.pcd: header says 1000 points"),
    ("lying.pcd", "t.tum", "lying.pcd: header says 5000 points"),
    ("garbage.ply", "t.tum", "garbage.ply: PLY header has no end_header"),
    ("empty.pcd", "t.tum", "empty.pcd: the cloud has no valid points"),
    ("m.pcd", "bad.tum", "bad.tum:2: 7 columns where earlier lines have 8"),
    ("missing.pcd", "t.tum", "missing.pcd: cannot read"),
])
def test_bad_input_is_one_line_and_exit_2(bad_files, map_name, traj_name, problem):
    r = threedeg("build-db", "--map", map_name, "--trajectory", traj_name, "--out", "db", cwd=bad_files)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and problem in lines[0], r.stderr
    assert "Traceback" not in r.stderr
    assert not (bad_files / "db").exists(), "nothing may be written on bad input"


def test_unknown_lidar_is_refused(bad_files):
    r = threedeg("build-db", "--map", "m.pcd", "--trajectory", "t.tum", "--out", "db", "--lidar", "nosuch",
                 cwd=bad_files)
    assert r.returncode == 2 and "unknown LiDAR 'nosuch'" in r.stderr and "Traceback" not in r.stderr


def test_a_cold_locate_imports_neither_scipy_nor_torch(tiny_world):
    """What a cold ``threedeg locate`` loads is its start-up time: scipy.spatial alone was a third of a second of
    it, and the runtime never needs torch. The answer must still be a pose."""
    seq, db = tiny_world
    code = ("import sys\n"
            "from threedeg.cli import main\n"
            f"sys.argv = ['threedeg', 'locate', '--db', {str(db)!r}, {str(seq.scan_paths[0])!r}, '--json']\n"
            "try:\n    main()\nexcept SystemExit as e:\n    code = e.code\n"
            "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('scipy', 'torch'))\n"
            "print(heavy, code, file=sys.stderr)\n"
            "sys.exit(9 if heavy else code)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert '"success": true' in r.stdout
