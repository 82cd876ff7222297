"""The CLI's error handling: an OSError anywhere in a command is one line naming the path and the problem
(exit 2), stdout on a full disk or a closed pipe too; anything else unexpected is an internal error: one line
naming a crash file that holds the traceback (exit 3). Never a traceback, never exit 1 for a crash."""

from __future__ import annotations

import errno
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from robust_cli import assert_refused, cli

import threedeg.demo


def _entry(*args, **kwargs) -> subprocess.CompletedProcess:
    """The real entry point in a subprocess (python -m threedeg.cli)."""
    return subprocess.run([sys.executable, "-m", "threedeg.cli", *map(str, args)], stderr=subprocess.PIPE,
                          text=True, timeout=180, **kwargs)


def _one_line(stderr: str) -> str:
    assert "Traceback" not in stderr and "Exception ignored" not in stderr, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("threedeg: "), lines[0]
    return lines[0]


def test_locate_json_to_a_full_disk(db, scan_path):
    """ENOSPC when stdout is flushed: one line naming standard output, and no second error at interpreter
    exit (which would also turn the exit code into 120)."""
    with open("/dev/full", "w") as full:
        p = _entry("locate", scan_path, "--db", db, "--json", stdout=full)
    assert p.returncode == 2, p.stderr
    line = _one_line(p.stderr)
    assert "standard output" in line and "No space left on device" in line, line


def test_locate_into_a_closed_pipe(db, scan_path):
    proc = subprocess.Popen([sys.executable, "-m", "threedeg.cli", "locate", str(scan_path), "--db", str(db)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc.stdout.close()  # the reader is gone before anything is printed (`threedeg locate … | true`)
    _, stderr = proc.communicate(timeout=180)
    assert proc.returncode == 2, stderr
    assert "standard output: Broken pipe" in _one_line(stderr)


def test_help_to_a_full_disk():
    with open("/dev/full", "w") as full:
        p = _entry("--help", stdout=full)
    assert p.returncode == 2 and "standard output" in _one_line(p.stderr)


def _stage_doing(action):
    """A stand-in for the demo stage that performs a real failing OS call."""
    def cmd_demo(out):
        action()
        return 0
    return cmd_demo


def _write(path):
    def action():
        with open(path, "w") as f:
            f.write("x")
    return action


OS_ERRORS = {
    # name: (the failing call, given tmp_path; the path the line must name; errno)
    "ENOTDIR": (lambda t: _write(t / "file" / "out.json"), lambda t: t / "file" / "out.json", errno.ENOTDIR),
    "EISDIR": (lambda t: _write(t / "folder"), lambda t: t / "folder", errno.EISDIR),
    "ENOENT": (lambda t: _write(t / "no" / "such" / "out.json"), lambda t: t / "no", errno.ENOENT),
    "ENOENT in /proc": (lambda t: lambda: os.mkdir("/proc/threedeg-test"), lambda t: "/proc/threedeg-test",
                        errno.ENOENT),
    "EACCES in /sys": (lambda t: _write("/sys/kernel/threedeg-test"), lambda t: "/sys/kernel/threedeg-test",
                       errno.EACCES),
    "EBUSY": (lambda t: lambda: os.rmdir("/"), lambda t: "/", errno.EBUSY),
    "rename onto a folder": (lambda t: lambda: os.rename(t / "file", t / "folder"), lambda t: t / "folder",
                             errno.EISDIR),
}


@pytest.mark.parametrize("name", OS_ERRORS)
def test_os_error_is_one_line_naming_the_path(name, tmp_path, monkeypatch):
    (tmp_path / "file").write_text("x")
    (tmp_path / "folder").mkdir()
    make, named, code = OS_ERRORS[name]
    try:
        make(tmp_path)()
    except OSError as exc:
        if exc.errno != code:
            pytest.skip(f"this machine gives {errno.errorcode.get(exc.errno)} here, not {errno.errorcode[code]}")
    else:
        pytest.skip("the call did not fail on this machine")
    monkeypatch.setattr(threedeg.demo, "cmd_demo", _stage_doing(make(tmp_path)))
    line = assert_refused(cli("demo", "--out", tmp_path / "demo"), str(named(tmp_path)))
    assert os.strerror(code) in line, line


def test_permission_denied_on_an_input(db, scan_path, tmp_path):
    if os.geteuid() == 0:
        pytest.skip("root reads a file whatever its mode")
    locked = tmp_path / "locked.pcd"
    locked.write_bytes(scan_path.read_bytes())
    locked.chmod(0)
    assert_refused(cli("locate", locked, "--db", db), "locked.pcd", "Permission denied")


def test_an_unexpected_error_is_an_internal_error_with_a_crash_file(tmp_path, monkeypatch):
    def cmd_demo(out):
        raise RuntimeError("a bug\nover two lines")

    monkeypatch.setattr(threedeg.demo, "cmd_demo", cmd_demo)
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    monkeypatch.setattr("tempfile.tempdir", None)  # re-read TMPDIR
    r = cli("demo", "--out", tmp_path / "demo")
    assert r.exit_code == 3, (r.exit_code, r.stderr)
    assert isinstance(r.exception, SystemExit)
    line = _one_line(r.stderr)
    m = re.fullmatch(r"threedeg: internal error: RuntimeError: a bug over two lines, details in (\S+)", line)
    assert m, line
    crash = Path(m.group(1))
    assert crash.parent == tmp_path and crash.name.startswith("threedeg-crash-") and crash.suffix == ".txt"
    report = crash.read_text()
    assert "Traceback (most recent call last)" in report and "RuntimeError: a bug" in report
    assert "in cmd_demo" in report  # the frame that raised
    assert not (tmp_path / "demo").exists()


def test_internal_error_in_a_subprocess_exits_3(tmp_path):
    """A bug in a stage, through the real entry point: exit 3, one line, the traceback only in the file."""
    code = ("import sys, threedeg.demo, threedeg.cli\n"
            "def boom(out): return {}['missing']\n"
            "threedeg.demo.cmd_demo = boom\n"
            "sys.argv = ['threedeg', 'demo', '--out', sys.argv[1]]\n"
            "threedeg.cli.main()\n")
    p = subprocess.run([sys.executable, "-c", code, str(tmp_path / "demo")], capture_output=True, text=True,
                       timeout=120, env={**os.environ, "TMPDIR": str(tmp_path)})
    assert p.returncode == 3, p.stderr
    line = _one_line(p.stderr)
    assert "internal error: KeyError: 'missing'" in line
    crash = Path(line.rsplit("details in ", 1)[1])
    assert crash.parent == tmp_path and "KeyError: 'missing'" in crash.read_text()
    assert p.stdout == ""
