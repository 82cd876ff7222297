"""`--rerun OUT.rrd` on `locate` and `run`: a recording is written (through the output guard), nothing of the
user's is replaced."""

from __future__ import annotations

import pytest

pytest.importorskip("rerun", reason="needs the 'viz' extra (rerun-sdk)")


def test_locate_and_run_write_a_recording(tiny_world, tmp_path):
    from threedeg.io import write_points
    from threedeg.relocalize import cmd_locate
    from threedeg.trigger import cmd_run

    seq, db = tiny_world
    write_points(tmp_path / "scan.pcd", seq.scan(2).xyz)
    assert cmd_locate(tmp_path / "scan.pcd", db, top_k=5, rerun=tmp_path / "one.rrd") == 0
    assert cmd_run(seq.root / "scans", db, trigger="always", out=tmp_path / "run.jsonl", top_k=5,
                   rerun=tmp_path / "run.rrd") == 0
    for name in ("one.rrd", "run.rrd"):
        rrd = tmp_path / name
        assert rrd.stat().st_size > 10_000 and rrd.read_bytes()[:3] == b"RRF"
    assert not list(tmp_path.glob(".*.tmp"))
    # The entity paths stand in the file's chunk metadata, uncompressed.
    data = (tmp_path / "run.rrd").read_bytes()
    assert all(name in data for name in (b"map/places", b"scan", b"candidates", b"answers", b"trajectory")), data[:64]


def test_a_file_that_is_not_a_recording_is_not_replaced(tiny_world, tmp_path):
    from threedeg.errors import InputError
    from threedeg.io import write_points
    from threedeg.relocalize import cmd_locate

    seq, db = tiny_world
    write_points(tmp_path / "scan.pcd", seq.scan(0).xyz)
    mine = tmp_path / "notes.rrd"
    mine.write_text("my notes\n")
    with pytest.raises(InputError, match="not an earlier Rerun recording"):
        cmd_locate(tmp_path / "scan.pcd", db, rerun=mine)
    assert mine.read_text() == "my notes\n"
    with pytest.raises(InputError, match="is an input"):
        cmd_locate(tmp_path / "scan.pcd", db, rerun=tmp_path / "scan.pcd")


def test_spawning_a_viewer_without_a_display_is_one_line(tiny_world, tmp_path, monkeypatch):
    import sys

    from threedeg.errors import InputError
    from threedeg.relocalize import cmd_locate

    if not sys.platform.startswith("linux"):
        pytest.skip("the display test is Linux's (DISPLAY / WAYLAND_DISPLAY)")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    _, db = tiny_world
    with pytest.raises(InputError, match="needs a display"):
        cmd_locate(tmp_path / "any.pcd", db, rerun_spawn=True)
