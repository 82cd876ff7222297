"""Outputs: a command writes only into a new path, an empty folder or an earlier output of its own kind; never over
one of its inputs, a device or a folder of the user's (issue 21). Each refusal is exit 2 and one line, and the
user's files are the same bytes afterwards; permissions follow the umask; SIGTERM leaves no temporary behind."""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
from robust_cli import assert_refused, cli

from threedeg.io.outputs import check_output_dir
from threedeg.model.runtime import DEFAULT_MODEL_DIR


def snapshot(folder: Path) -> dict:
    """Every entry under ``folder`` (and the names beside it): relative path → sha256 (files) or its kind."""
    folder = Path(folder)
    seen = {"..": sorted(os.listdir(folder.parent))}
    for p in sorted(folder.rglob("*")):
        rel = str(p.relative_to(folder))
        seen[rel] = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else stat.filemode(p.lstat().st_mode)
    return seen


@pytest.fixture
def seq(world, tmp_path) -> Path:
    """A private copy of the simulated sequence folder."""
    return Path(shutil.copytree(world, tmp_path / "seq"))


@pytest.fixture
def mymaps(world, tmp_path) -> Path:
    """The issue's folder: a user's map, its trajectory and notes."""
    folder = tmp_path / "mymaps"
    folder.mkdir()
    for name in ("map.pcd", "map_trajectory.tum"):
        shutil.copy(world / name, folder / name)
    (folder / "notes.txt").write_text("survey of 3 May, level -240\n")
    return folder


def refused_untouched(folder: Path, *args, names=()) -> str:
    """Run ``threedeg ARGS``: exit 2, one line naming ``names``, ``folder`` byte for byte as before."""
    before = snapshot(folder)
    line = assert_refused(cli(*args), *names)
    assert snapshot(folder) == before
    return line


def build(map_: Path, trajectory: Path, out: Path):
    return cli("build-db", "--map", map_, "--trajectory", trajectory, "--out", out, "--spacing", "2")


# ------------------------------------------------------------------------------------------ the commands
def test_build_db_into_the_folder_of_its_inputs_is_refused(mymaps):
    line = refused_untouched(mymaps, "build-db", "--map", mymaps / "map.pcd", "--trajectory",
                             mymaps / "map_trajectory.tum", "--out", mymaps, names=[str(mymaps)])
    assert "holds an input" in line


def test_build_db_over_a_sequence_the_map_or_a_device_is_refused(seq, mymaps, tmp_path):
    m, t = mymaps / "map.pcd", mymaps / "map_trajectory.tum"
    line = refused_untouched(seq, "build-db", "--map", m, "--trajectory", t, "--out", seq, names=[str(seq)])
    assert "not an empty folder or an earlier place database" in line
    refused_untouched(mymaps, "build-db", "--map", m, "--trajectory", t, "--out", m, names=[str(m)])
    refused_untouched(mymaps, "build-db", "--map", m, "--trajectory", t, "--out", "/dev/null", names=["/dev/null"])
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    (tmp_path / "notes.txt").write_text("mine")
    refused_untouched(tmp_path, "build-db", "--map", m, "--trajectory", t, "--out", tmp_path / "notes.txt")


def test_build_db_out_root_is_refused_before_any_write(mymaps, monkeypatch):
    """``--out /``: the guard refuses before the file system is written at all (every way of writing that the
    command has is made to fail the test, so nothing is risked in /)."""
    import tempfile

    import threedeg.database
    import threedeg.io.outputs

    assert threedeg.database and threedeg.io.outputs  # imported before the writers are replaced

    def no_write(*args, **kwargs):
        raise AssertionError(f"a write was tried: {args}")

    before = sorted(os.listdir("/"))
    with monkeypatch.context() as patch:
        patch.setattr(sys, "dont_write_bytecode", True)
        for mod, name in ((os, "mkdir"), (os, "makedirs"), (os, "rename"), (os, "replace"), (os, "rmdir"),
                          (os, "unlink"), (shutil, "rmtree"), (shutil, "copytree"), (tempfile, "mkdtemp"),
                          (tempfile, "mkstemp"), (Path, "mkdir"), (Path, "rename"), (Path, "write_text"),
                          (Path, "write_bytes")):
            patch.setattr(mod, name, no_write)
        r = build(mymaps / "map.pcd", mymaps / "map_trajectory.tum", Path("/"))
        demo = cli("demo", "--out", "/")
    assert "holds an input" in assert_refused(r, "/")
    assert_refused(demo, "/")
    assert sorted(os.listdir("/")) == before


def test_evaluate_report_over_its_sequence_or_database_is_refused(seq, db):
    line = refused_untouched(seq, "evaluate", "--db", db, seq, "--report", seq, names=[str(seq)])
    assert "is an input" in line
    refused_untouched(db, "evaluate", "--db", db, seq, "--report", db, names=[str(db)])


def test_run_out_over_an_input_scan_or_a_device_is_refused(seq, db):
    scans = seq / "scans"
    refused_untouched(seq, "run", scans, "--db", db, "--trigger", "always", "--out", scans / "000001.pcd",
                      names=[str(scans / "000001.pcd")])
    for device in ("/dev/null", "/dev/full"):
        refused_untouched(seq, "run", scans, "--db", db, "--out", device, names=[device])
        assert stat.S_ISCHR(os.stat(device).st_mode)  # still the device node, not a regular file
    line = refused_untouched(seq, "run", scans, "--db", db, "--out", seq / "map.pcd")  # a file of the user's
    assert "not an earlier output of 'threedeg run'" in line
    refused_untouched(seq, "run", scans, "--db", db, "--out", seq)


def test_run_out_dash_writes_to_stdout_and_an_earlier_output_is_replaced(seq, db, tmp_path):
    r = cli("run", seq / "scans", "--db", db, "--trigger", "always", "--out", "-")
    assert r.exit_code in (0, 1), r.stderr
    assert [line.startswith('{"scan": ') for line in r.stdout.splitlines()] == [True] * 2
    assert not Path("-").exists()
    out = tmp_path / "run.jsonl"
    for _ in range(2):  # the second run replaces the first one's output
        r = cli("run", seq / "scans", "--db", db, "--trigger", "always", "--out", out)
        assert r.exit_code in (0, 1), r.stderr
        assert out.read_text().count("\n") == 2


def test_other_commands_refuse_what_is_not_their_output(seq, tmp_path):
    (tmp_path / "file").write_text("mine")
    assert_refused(cli("demo", "--out", tmp_path / "file"), str(tmp_path / "file"))
    refused_untouched(seq, "demo", "--out", seq, names=[str(seq)])
    refused_untouched(tmp_path, "simulate", "tiny-tunnel", "--out", tmp_path / "file")
    refused_untouched(tmp_path, "simulate", "tiny-tunnel", "--out", tmp_path / "new", "--preview", "/dev/null")
    refused_untouched(seq, "simulate", "tiny-tunnel", "--out", tmp_path / "new", "--preview", seq / "map.pcd")
    (tmp_path / "bag").mkdir()
    line = refused_untouched(seq, "import", tmp_path / "bag", "--out", seq)  # a simulated sequence, not an import
    assert "written by 'threedeg import'" in line
    refused_untouched(seq, "train", seq, "--out", seq, names=[str(seq)])
    assert not [p for p in tmp_path.iterdir() if p.name.startswith((".new.", ".file.", ".seq."))]


def test_classifier_refit_in_place_is_refused(tmp_path, seq):
    pytest.importorskip("torch")
    model = Path(shutil.copytree(DEFAULT_MODEL_DIR, tmp_path / "model"))
    line = refused_untouched(model, "train", seq, "--classifier-only", "--init", model, "--out", model)
    assert "is the --init model" in line


# ------------------------------------------------------------------------------------------ what is accepted
def test_an_earlier_database_is_replaced_and_an_empty_folder_accepted(mymaps, tmp_path):
    m, t = mymaps / "map.pcd", mymaps / "map_trajectory.tum"
    out = tmp_path / "db"
    out.mkdir()  # empty: accepted
    assert build(m, t, out).exit_code == 0
    (out / "stale.txt").write_text("from before")
    r = build(m, t, out)  # an earlier database: replaced whole
    assert r.exit_code == 0, r.stderr
    assert (out / "database.json").is_file() and not (out / "stale.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["db", "mymaps"]  # no temp or trash folder left


@pytest.mark.parametrize("umask, dir_mode, file_mode", [(0o022, 0o755, 0o644), (0o027, 0o750, 0o640)])
def test_permissions_follow_the_umask(mymaps, world, tmp_path, umask, dir_mode, file_mode):
    old = os.umask(umask)
    try:
        r = build(mymaps / "map.pcd", mymaps / "map_trajectory.tum", tmp_path / "db")
        assert r.exit_code == 0, r.stderr
        r = cli("run", world / "scans", "--db", tmp_path / "db", "--out", tmp_path / "run.jsonl")
        assert r.exit_code in (0, 1), r.stderr
    finally:
        os.umask(old)
    entries = [tmp_path / "db", *(tmp_path / "db").rglob("*"), tmp_path / "run.jsonl"]
    modes = {str(p): stat.S_IMODE(p.stat().st_mode) for p in entries}
    assert all(modes[str(p)] == (dir_mode if p.is_dir() else file_mode) for p in entries), modes


# ------------------------------------------------------------------------------------------ SIGTERM
def _sigterm_mid_save(mymaps: Path, out: Path) -> subprocess.CompletedProcess | None:
    """Start ``threedeg build-db`` and send it SIGTERM as soon as its staged folder appears (mid-save)."""
    p = subprocess.Popen([sys.executable, "-m", "threedeg.cli", "build-db", "--map", str(mymaps / "map.pcd"),
                          "--trajectory", str(mymaps / "map_trajectory.tum"), "--out", str(out), "--spacing", "2"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    hit = False
    while p.poll() is None:
        if any(n.startswith(f".{out.name}.") and n.endswith(".tmp") for n in os.listdir(out.parent)):
            p.send_signal(signal.SIGTERM)
            hit = True
            break
        time.sleep(0.001)
    stdout, stderr = p.communicate(timeout=120)
    return subprocess.CompletedProcess(p.args, p.returncode, stdout, stderr) if hit else None


def test_sigterm_mid_save_leaves_no_temporary_and_the_earlier_database(mymaps, tmp_path):
    out = tmp_path / "db"
    assert build(mymaps / "map.pcd", mymaps / "map_trajectory.tum", out).exit_code == 0
    before = snapshot(out)
    for _ in range(3):  # the staged folder lives for a fraction of a second; a run that ends first is tried again
        r = _sigterm_mid_save(mymaps, out)
        if r is not None and r.returncode == 128 + signal.SIGTERM:
            break
        time.sleep(0.1)
    else:
        pytest.fail("SIGTERM never reached build-db while it was saving")
    assert r.stderr.decode().strip().splitlines() == ["threedeg: terminated (SIGTERM); partial outputs removed"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["db", "mymaps"]  # no .db.XXXX.tmp (or .old) left
    if snapshot(out) != before:  # a signal that fell in the swap waits for it: then the new database is whole
        from threedeg.database import PlaceDatabase

        assert len(PlaceDatabase.load(out)) > 0


def test_a_sigterm_during_the_swap_waits_for_it(tmp_path, monkeypatch):
    """Between the two renames neither folder is in place: SIGTERM is held until the new one is."""
    from threedeg.io import atomic, outputs

    outputs.install_signal_cleanup()  # as the CLI does
    if signal.getsignal(signal.SIGTERM) is not outputs._on_sigterm:
        pytest.skip("the test runner handles SIGTERM itself")
    monkeypatch.setattr(outputs, "_terminating", False)
    dest = tmp_path / "out"
    dest.mkdir()
    (dest / "old.txt").write_text("old")
    real_replace = os.replace
    calls = []

    def replace_then_signal(src, dst):  # SIGTERM arrives right after the first rename of the swap
        real_replace(src, dst)
        calls.append(dst)
        if len(calls) == 1:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)

    with pytest.raises(SystemExit) as exc:
        with outputs.staged_dir(dest) as tmp:
            (tmp / "new.txt").write_text("new")
            monkeypatch.setattr(atomic.os, "replace", replace_then_signal)
    assert exc.value.code == 128 + signal.SIGTERM
    assert len(calls) == 2  # both renames ran before the signal was acted on
    assert sorted(p.name for p in dest.iterdir()) == ["new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no temp or trash folder left


def test_each_kind_knows_its_own_earlier_output_and_no_other(tmp_path):
    """The markers: a folder of one kind is accepted as that kind's output and refused as every other's."""
    import json

    from threedeg.errors import InputError
    from threedeg.io.outputs import KINDS, write_marker

    def folder(name, files):
        f = tmp_path / name
        f.mkdir()
        for rel, text in files.items():
            (f / rel).parent.mkdir(parents=True, exist_ok=True)
            (f / rel).write_text(text)
        return f

    made = {
        "database": folder("db", {"database.json": json.dumps({"format": "threedeg-place-database"})}),
        "model": folder("model", {"config.json": json.dumps({"format_version": 1, "variant": "3deg-eq",
                                                             "files": {}})}),
        "simulate": folder("sim", {"meta.json": json.dumps({"generator": "threedeg.sim 0.1.0"})}),
        "import": folder("imp", {"meta.json": json.dumps({"generator": "threedeg import 1"})}),
        "report": folder("report", {"index.md": "# report"}),
        "demo": folder("demo", {"summary.json": "{}"}),
    }
    write_marker(made["report"], "report")
    write_marker(made["demo"], "demo")
    made["stopped training"] = folder("stopped", {"checkpoint/state.json": "{}"})
    for name, path in made.items():
        mine = "model" if name == "stopped training" else name
        for kind in KINDS:
            if kind == mine:
                assert check_output_dir(path, kind) == path
            else:
                with pytest.raises(InputError, match="not an empty folder or an earlier"):
                    check_output_dir(path, kind)
    fifo = tmp_path / "fifo-db"
    fifo.mkdir()
    os.mkfifo(fifo / "database.json")  # a marker that is no regular file is not read (it would block)
    with pytest.raises(InputError, match="not an empty folder"):
        check_output_dir(fifo, "database")


SIGTERM_AFTER_MKTEMP = r"""
import os, signal, sys, tempfile
from pathlib import Path
from threedeg.io import outputs
outputs.install_signal_cleanup()
name = "mkdtemp" if sys.argv[2] == "dir" else "mkstemp"
made = getattr(tempfile, name)
def made_then_signalled(*args, **kwargs):
    out = made(*args, **kwargs)
    os.kill(os.getpid(), signal.SIGTERM)
    return out
setattr(tempfile, name, made_then_signalled)
staged = outputs.staged_dir if sys.argv[2] == "dir" else outputs.staged_file
with staged(Path(sys.argv[1]) / "out"):
    print("the block ran although SIGTERM came before it")
"""


@pytest.mark.parametrize("kind", ["dir", "file"])
def test_a_sigterm_just_as_the_temporary_is_made_leaves_nothing(tmp_path, kind):
    """The signal lands right after mkdtemp/mkstemp returns (where the subprocess test above once caught a
    temporary that no cleanup knew of): it is held until the temporary is registered, and the exit removes it.
    A fresh interpreter, so that no other test's threads or handlers are in the way."""
    p = subprocess.run([sys.executable, "-c", SIGTERM_AFTER_MKTEMP, str(tmp_path), kind], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 128 + signal.SIGTERM, p.stderr
    assert "block ran" not in p.stdout
    assert sorted(x.name for x in tmp_path.iterdir()) == []
