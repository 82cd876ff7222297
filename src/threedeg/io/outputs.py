"""What a command may write over, and how it writes: nothing of the user's is replaced.

Every command that writes calls a guard before any work: an output folder must be absent, an empty folder, or
an earlier output of the same kind that the command recognises by its marker (a database's ``database.json``, a
model's ``config.json``, a sequence's ``meta.json``, the ``threedeg-output.json`` of an evaluate report or a demo
folder); an output file must be absent or a regular file of its kind (``run``'s JSON Lines, a PNG, a Rerun
recording). Neither may be, or hold, one of the command's inputs, and an existing output file may not lie in an
input folder.
Anything else is an ``InputError`` naming the path, and nothing is touched.

Writes are staged: a temporary sibling is filled, given the permissions the umask asks for, and renamed into
place (``staged_dir``, ``staged_file``). The temporary is removed on any error and on SIGINT/SIGTERM
(``install_signal_cleanup``, called by the CLI), so a stopped command leaves the path as it was.
"""

from __future__ import annotations

import atexit
import json
import os
import shutil
import signal
import stat
import tempfile
import threading
from collections.abc import Iterable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

from threedeg.errors import InputError
from threedeg.io import atomic

MARKER = "threedeg-output.json"
_MARKER_FORMATS = {"report": "threedeg-evaluate-report", "demo": "threedeg-demo"}
_JSON_MAX_BYTES = 1 << 20  # a marker file is a few hundred bytes; a bigger one is not ours and is not read

_live: set[str] = set()  # temporaries being written, removed at exit if their own cleanup could not run


# -------------------------------------------------------------------------------------------- permissions
def current_umask() -> int:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # no /proc: read it by setting it (and put it back at once)
    os.umask(mask)
    return mask


def dir_mode() -> int:
    return 0o777 & ~current_umask()


def file_mode() -> int:
    return 0o666 & ~current_umask()


def _apply_umask(root: Path) -> None:
    """Folders 0o777 and files 0o666 less the umask, as a plain mkdir/open would make them (mkdtemp and mkstemp
    make 0700/0600, copies keep their source's mode)."""
    dmode, fmode = dir_mode(), file_mode()
    os.chmod(root, dmode)
    for folder, dirs, files in os.walk(root):
        for name in dirs + files:
            p = os.path.join(folder, name)
            if not os.path.islink(p):
                os.chmod(p, dmode if name in dirs else fmode)


# -------------------------------------------------------------------------------------------- recognisers
def _read_json(path: Path) -> dict | None:
    """A small regular JSON file as a dict, else None (a FIFO, a device or a huge file is not read)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError:
        return None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_size > _JSON_MAX_BYTES:
            return None
        with os.fdopen(fd, "rb") as f:
            fd = -1
            value = json.loads(f.read())
    except (OSError, ValueError):
        return None
    finally:
        if fd >= 0:
            os.close(fd)
    return value if isinstance(value, dict) else None


def _is_database(folder: Path) -> bool:
    header = _read_json(folder / "database.json")
    return header is not None and header.get("format") == "threedeg-place-database"  # threedeg.database.FORMAT


def _is_model(folder: Path) -> bool:
    config = _read_json(folder / "config.json")
    if config is not None:
        return all(k in config for k in ("format_version", "variant", "files"))
    # a training run stopped before its first export holds only its checkpoint folder
    return [p.name for p in folder.iterdir()] == ["checkpoint"] and (folder / "checkpoint").is_dir()


def _sequence_by(generator: str):
    def recognise(folder: Path) -> bool:
        meta = _read_json(folder / "meta.json")
        return meta is not None and str(meta.get("generator", "")).startswith(generator)

    return recognise


def _marked(kind: str):
    def recognise(folder: Path) -> bool:
        marker = _read_json(folder / MARKER)
        return marker is not None and marker.get("format") == _MARKER_FORMATS[kind]

    return recognise


def _is_demo(folder: Path) -> bool:
    if _marked("demo")(folder):
        return True
    # a demo folder of a version before the marker: its summary.json, PNG and database
    summary = _read_json(folder / "summary.json")
    return (summary is not None and {"world", "success_rate", "queries"} <= set(summary)
            and (folder / "demo.png").is_file() and _is_database(folder / "database"))


# kind: (what the messages call it, how the command recognises its own earlier output)
KINDS = {
    "database": ("place database (database.json)", _is_database),
    "model": ("model folder (config.json)", _is_model),
    "simulate": ("sequence folder written by 'threedeg simulate' (meta.json)", _sequence_by("threedeg.sim ")),
    "import": ("sequence folder written by 'threedeg import' (meta.json)", _sequence_by("threedeg import ")),
    "report": (f"evaluate report ({MARKER})", _marked("report")),
    "demo": (f"demo folder ({MARKER})", _is_demo),
}


def _head(path: Path, size: int = 1 << 16) -> bytes:
    with open(path, "rb") as f:
        return f.read(size)


def _is_run_output(path: Path) -> bool:
    """JSON Lines of ``threedeg run``: empty, or a first line that is one scan's record."""
    first = _head(path).split(b"\n", 1)[0]
    if not first.strip():
        return True
    try:
        record = json.loads(first)
    except ValueError:
        return False
    return isinstance(record, dict) and "scan" in record and "triggered" in record


def _is_png(path: Path) -> bool:
    head = _head(path, 8)
    return not head or head == b"\x89PNG\r\n\x1a\n"


def _is_rrd(path: Path) -> bool:
    """A Rerun recording (``--rerun``): empty, or its format's magic (RRF0, RRF1, RRF2 …)."""
    head = _head(path, 4)
    return not head or (head[:3] == b"RRF" and head[3:4].isdigit())


# kind of an output file: (what the messages call it, how the command recognises its own earlier output)
FILE_KINDS = {
    "run": ("output of 'threedeg run' (JSON Lines)", _is_run_output),
    "png": ("PNG image", _is_png),
    "rrd": ("Rerun recording (.rrd)", _is_rrd),
}


def write_marker(folder: Path, kind: str) -> None:
    """The file by which a later run recognises ``folder`` as its own earlier output (and may replace it)."""
    from threedeg import __version__

    note = "written by threedeg; a later run given this folder as its output replaces the whole folder"
    (Path(folder) / MARKER).write_text(json.dumps({"format": _MARKER_FORMATS[kind], "threedeg_version": __version__,
                                                   "note": note}, indent=2) + "\n")


# -------------------------------------------------------------------------------------------- the guard
def _real(path: Path) -> Path:
    return Path(os.path.realpath(path))


def _what(path: Path) -> str:
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return "a broken symbolic link"
    for test, name in ((stat.S_ISDIR, "a folder"), (stat.S_ISREG, "a file"), (stat.S_ISCHR, "a device"),
                       (stat.S_ISBLK, "a device"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def _check_inputs(out: Path, real: Path, inputs: Iterable, option: str) -> list[Path]:
    """Refuse an output that is one of the inputs or a folder holding one; returns the inputs that exist."""
    given = [Path(p) for p in inputs if p is not None and os.path.lexists(p)]
    for src in given:
        src_real = _real(src)
        if src_real == real:
            raise InputError(f"{out}: is an input of this command ({src}); nothing was changed (choose another "
                             f"{option})")
        if real in src_real.parents:
            raise InputError(f"{out}: holds an input of this command ({src}); nothing was changed (choose "
                             f"another {option})")
    return given


def _check_writable(out: Path, real: Path, option: str) -> None:
    """The nearest folder that exists above ``out`` is a folder we may create files in (tried with a probe file
    there, removed at once): a command should not fail on its output only after all its work."""
    above = real.parent
    while not os.path.lexists(above):
        above = above.parent
    if not above.is_dir():
        raise InputError(f"{out}: {above} is {_what(above)}, not a folder (choose another {option})")
    try:
        fd, probe = tempfile.mkstemp(prefix=".threedeg-probe-", dir=above)
    except OSError as exc:
        raise InputError(f"{out}: cannot write in {above} ({exc.strerror or exc}); choose another {option}") from None
    os.close(fd)
    os.unlink(probe)


def check_output_dir(out: Path, kind: str, inputs: Iterable = (), option: str = "--out") -> Path:
    """The guard for an output folder (see the module docstring); raises InputError, touching nothing.
    Returns the path to write (a symbolic link's target, so the link stays)."""
    out = Path(out)
    what, recognise = KINDS[kind]
    real = _real(out)
    _check_inputs(out, real, inputs, option)
    if os.path.lexists(out):
        if not out.is_dir():
            raise InputError(f"{out}: exists and is {_what(out)}, not a folder; nothing was changed (choose another "
                             f"{option})")
        if os.path.ismount(real):
            raise InputError(f"{out}: is a mount point, which cannot be replaced; give a new folder inside it "
                             f"as {option}")
        try:
            busy = any(real.iterdir())
            ours = busy and recognise(real)
        except OSError as exc:
            raise InputError(f"{out}: cannot read the folder ({exc.strerror or exc})") from None
        if busy and not ours:
            raise InputError(f"{out}: exists and is not an empty folder or an earlier {what}; nothing was changed "
                             f"(choose another {option})")
    _check_writable(out, real, option)
    return real if out.is_symlink() else out


def check_output_file(out: Path | str, kind: str, inputs: Iterable = (), option: str = "--out",
                      stdout_ok: bool = False) -> Path | None:
    """The guard for an output file: absent, or a regular file that is an earlier output of ``kind`` (see
    FILE_KINDS) and lies neither among the inputs nor in an input folder. Returns the path to write (a symbolic
    link's target, so the link stays), or None for ``-`` when ``stdout_ok`` (write to stdout)."""
    if stdout_ok and str(out) == "-":
        return None
    out = Path(out)
    what, recognise = FILE_KINDS[kind]
    real = _real(out)
    given = _check_inputs(out, real, inputs, option)
    if os.path.lexists(out):
        if not os.path.exists(out) or not stat.S_ISREG(os.stat(out).st_mode):
            raise InputError(f"{out}: exists and is {_what(out)}, not a regular file; nothing was changed (choose "
                             f"another {option})")
        for src in given:
            if src.is_dir() and _real(src) in real.parents:
                raise InputError(f"{out}: lies in the input folder {src}; writing it would change an input "
                                 f"(choose another {option})")
        try:
            ours = recognise(real)
        except OSError as exc:
            raise InputError(f"{out}: cannot read it ({exc.strerror or exc})") from None
        if not ours:
            raise InputError(f"{out}: exists and is not an earlier {what}; nothing was changed (choose another "
                             f"{option})")
    _check_writable(out, real, option)
    return real if out.is_symlink() else out


# -------------------------------------------------------------------------------------------- staged writes
@contextmanager
def staged_dir(dest: Path, keep_subfolders: bool = False) -> Iterator[Path]:
    """Yield a temporary sibling of ``dest`` to fill; when the block ends it replaces ``dest`` whole (with the
    umask's permissions); on an error or a signal it is removed and ``dest`` is as it was. ``keep_subfolders``
    carries ``dest``'s sub-folders (a model's training checkpoints) over into the new folder."""
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    # Made and registered with signals held: a SIGTERM between the two left the folder behind, unregistered.
    with atomic.signals_deferred():
        tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent))
        _live.add(str(tmp))
    moved: list[str] = []
    try:
        yield tmp
        _apply_umask(tmp)
        with atomic.signals_deferred():
            if keep_subfolders and dest.is_dir():
                for sub in dest.iterdir():
                    if sub.is_dir() and not sub.is_symlink() and not (tmp / sub.name).exists():
                        sub.rename(tmp / sub.name)
                        moved.append(sub.name)
            atomic.replace_dir(tmp, dest)
    except BaseException:
        for name in moved:  # the swap failed: the carried sub-folders go back where they were
            with suppress(OSError):
                (tmp / name).rename(dest / name)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        _live.discard(str(tmp))


@contextmanager
def staged_file(dest: Path) -> Iterator[Path]:
    """Yield a temporary path next to ``dest`` to write; renamed onto ``dest`` when the block ends, removed on an
    error or a signal. Its permissions follow the umask (mkstemp alone makes 0600)."""
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    with atomic.signals_deferred():  # as in staged_dir: never a temp that no cleanup knows of
        fd, name = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.name}.", suffix=".tmp")
        _live.add(name)
    try:
        try:
            os.fchmod(fd, file_mode())
        finally:
            os.close(fd)
        yield Path(name)
        os.replace(name, dest)
    except BaseException:
        with suppress(OSError):
            os.unlink(name)
        raise
    finally:
        _live.discard(name)


def _remove_live() -> None:
    for name in list(_live):
        if os.path.isdir(name) and not os.path.islink(name):
            shutil.rmtree(name, ignore_errors=True)
        else:
            with suppress(OSError):
                os.unlink(name)
        _live.discard(name)


# -------------------------------------------------------------------------------------------- signals
_installed = False
_terminating = False


def _on_sigterm(signum, frame) -> None:
    """SIGTERM as an exception (SystemExit 143), so that every staged write's cleanup runs; a second SIGTERM
    while that cleanup runs removes what is left and exits at once."""
    global _terminating
    exc = SystemExit(128 + signum)
    if atomic._deferring:  # inside a swap: raised when it is done
        atomic._pending.append(exc)
        return
    if _terminating:
        _remove_live()
        os._exit(128 + signum)
    _terminating = True
    with suppress(OSError):
        os.write(2, b"threedeg: terminated (SIGTERM); partial outputs removed\n")
    raise exc


def install_signal_cleanup() -> None:
    """Make SIGTERM unwind like Ctrl-C does (SIGINT already raises KeyboardInterrupt), and remove any temporary
    still registered at exit. Idempotent; does nothing outside the main thread or under a foreign handler."""
    global _installed
    if _installed or threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGTERM) not in (signal.SIG_DFL, None):
        return  # an embedding program handles SIGTERM itself
    signal.signal(signal.SIGTERM, _on_sigterm)
    atexit.register(_remove_live)
    _installed = True
