"""Event trigger: hysteresis, debounce, tracking-lost, --trigger always, bad settings."""

import pytest

from threedeg.errors import InputError
from threedeg.trigger import EventTrigger, TriggerConfig


def _fire(trigger, probs):
    return [trigger.update(p) for p in probs]


def test_junction_fires_once_per_junction_after_debounce():
    t = EventTrigger(TriggerConfig(on=0.6, off=0.4, debounce=2))
    probs = [0.1, 0.7, 0.1, 0.7, 0.8, 0.9, 0.5, 0.8, 0.3, 0.2, 0.9, 0.9]
    fired = _fire(t, probs)
    # 0.7 alone (index 1) is a blip: debounced. Index 4 is the 2nd scan above on → fires.
    # 0.5 then 0.8 (indices 6–7) stays above `off`: hysteresis keeps it from re-firing.
    # After 0.3 < off it re-arms; indices 10–11 fire again at the 2nd scan.
    assert [i for i, f in enumerate(fired) if f] == [4, 11]


def test_no_classifier_never_fires_in_junction_mode():
    t = EventTrigger(TriggerConfig())
    assert not any(_fire(t, [None] * 10))


def test_tracking_lost_fires_next_scan_and_retries_until_success():
    t = EventTrigger(TriggerConfig(max_retries=3))
    assert not t.update(0.1)
    t.tracking_lost()
    assert t.update(0.1) and t.reason == "tracking-lost"
    t.report(False)
    assert t.update(0.1)
    t.report(True)
    assert not t.update(0.1)
    # a failed junction re-localization keeps asking, at most max_retries scans
    t2 = EventTrigger(TriggerConfig(debounce=1, max_retries=2))
    assert t2.update(0.9)
    fired = []
    for _ in range(5):
        t2.report(False)
        fired.append(t2.update(0.9))
    assert fired == [True, True, False, False, False]


def test_always_mode():
    t = EventTrigger(TriggerConfig(mode="always"))
    assert all(_fire(t, [0.0, None, 1.0]))


@pytest.mark.parametrize("kwargs", [{"mode": "sometimes"}, {"on": 0.3, "off": 0.5}, {"debounce": 0}])
def test_bad_settings(kwargs):
    with pytest.raises(InputError):
        TriggerConfig(**kwargs)


# ------------------------------------------------------------------------------------------------------
# `threedeg run` over a folder of scans.

@pytest.fixture(scope="module")
def stream(tmp_path_factory):
    from threedeg.io.sequence import Sequence
    from threedeg.pipeline import build_database
    from threedeg.sim import simulate_sequence

    root = tmp_path_factory.mktemp("run")
    seq = Sequence.open(simulate_sequence("t-junction", root / "seq", seed=4, queries=6), need_map=True)
    build_database(seq.map.xyz, seq.map_trajectory, None, lidar=seq.lidar).save(root / "db")
    return root, seq


def test_run_always_writes_one_line_per_scan(stream):
    import json

    from threedeg.trigger import cmd_run

    root, seq = stream
    out = root / "out.jsonl"
    code = cmd_run(root / "seq" / "scans", root / "db", trigger="always", out=out, top_k=5)
    lines = [json.loads(s) for s in out.read_text().splitlines()]
    assert len(lines) == len(seq) and [r["scan"] for r in lines] == list(range(len(seq)))
    assert all(r["triggered"] for r in lines)
    assert all({"success", "pose", "candidates", "timing_ms"} <= set(r) for r in lines)
    # Why it fired and, from locate, why a scan was not localized: two keys, neither hiding the other.
    assert all(r["trigger"] == "always" and (r["reason"] is None) == r["success"] for r in lines)
    assert code == (0 if any(r["success"] for r in lines) else 1)
    assert not list(root.glob(".out.jsonl.*"))


def test_run_junction_mode_describes_every_scan(stream, capsys):
    import json

    from threedeg.trigger import cmd_run

    root, seq = stream
    cmd_run(root / "seq", root / "db", trigger="junction", out=None, top_k=5)
    lines = [json.loads(s) for s in capsys.readouterr().out.splitlines()]
    assert len(lines) == len(seq)
    for r in lines:
        assert set(r["classes"]) == {"straight", "junction", "turn"}
        assert ("success" in r) == r["triggered"]


def test_run_bad_input_exits_2(stream, tmp_path):
    import subprocess
    import sys

    root, _ = stream
    for args in (["--trigger", "sometimes", str(root / "seq" / "scans")], [str(tmp_path / "missing")]):
        p = subprocess.run([sys.executable, "-m", "threedeg.cli", "run", "--db", str(root / "db"), *args],
                           capture_output=True, text=True)
        assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_run_skips_a_scan_without_valid_points_and_goes_on(stream, tmp_path):
    import json
    import shutil

    import numpy as np

    from threedeg.io import write_points
    from threedeg.trigger import cmd_run

    root, _ = stream
    folder = tmp_path / "scans"
    folder.mkdir()
    good = sorted((root / "seq" / "scans").glob("*.pcd"))[:2]
    shutil.copy(good[0], folder / "000000.pcd")
    write_points(folder / "000001.pcd", np.full((3000, 3), np.nan, np.float32))  # a blocked sensor
    shutil.copy(good[1], folder / "000002.pcd")
    out = tmp_path / "out.jsonl"
    cmd_run(folder, root / "db", trigger="always", out=out, top_k=3)
    lines = [json.loads(s) for s in out.read_text().splitlines()]
    assert [r["scan"] for r in lines] == [0, 1, 2]
    assert lines[1]["triggered"] is False and "0 finite points" in lines[1]["skipped"] and "success" not in lines[1]
    assert lines[0]["triggered"] and lines[2]["triggered"] and "skipped" not in lines[2]


def test_atomic_lines_write_as_they_come_and_leave_nothing_on_error(tmp_path):
    import pytest

    from threedeg.trigger import AtomicLines

    out = tmp_path / "sub" / "out.jsonl"
    with AtomicLines(out) as sink:
        for i in range(3):
            sink.write(f'{{"scan": {i}}}')
        sink._file.flush()
        (tmp,) = out.parent.glob(".out.jsonl.*.tmp")
        assert tmp.read_text().count("\n") == 3 and not out.exists()  # on disk, not in a list
    assert out.read_text().splitlines() == ['{"scan": 0}', '{"scan": 1}', '{"scan": 2}']
    with pytest.raises(RuntimeError), AtomicLines(out) as sink:
        sink.write("half")
        raise RuntimeError("reader failed mid-stream")
    assert out.read_text().count("\n") == 3  # the earlier output is untouched
    assert sorted(p.name for p in out.parent.iterdir()) == ["out.jsonl"]  # no temp file left
