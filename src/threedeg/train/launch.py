"""`threedeg train --nproc N`: N training processes started by PyTorch's own launcher (torch.distributed.run, i.e.
`torchrun --standalone`), each running `python -m threedeg.train` with the same arguments (docs/design.md,
"Distributed training").

The launcher runs as a child process in its own session: its messages and every process's stderr go to files in
a new folder in the temp folder, rank 0's stdout (the epoch lines) to ours. A failed process is one line (which
one, its last error line, the folder); Ctrl-C or SIGTERM stop the launcher, which stops the processes.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from threedeg.errors import InputError

MAX_PROCESSES = 64
STOP_SECONDS = 60  # the launcher's own grace for its processes is 30 s


def launched_by_torchrun() -> bool:
    return "TORCHELASTIC_RUN_ID" in os.environ or "LOCAL_WORLD_SIZE" in os.environ


def visible_cpus() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def threads_per_process(local_processes: int, threads: int | None = None) -> int:
    """CPU threads of each process: `threads` when given, else the visible CPUs shared out."""
    if threads is not None:
        if threads < 1:
            raise InputError(f"--threads: at least 1, not {threads}")
        return threads
    return max(1, visible_cpus() // local_processes)


def check_processes(nproc: int, device: str, local_processes: int) -> None:
    """`--nproc` from 1 to 64, and on CUDA one GPU for each of this machine's processes."""
    if not 1 <= nproc <= MAX_PROCESSES:
        raise InputError(f"--nproc: from 1 to {MAX_PROCESSES} processes, not {nproc}")
    if local_processes == 1:
        return
    if str(device).startswith("cuda:"):
        raise InputError(f"--device {device}: names one GPU; with {local_processes} processes give --device cuda "
                         "(process i uses GPU i)")
    import torch

    gpus = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if (device == "cuda" or (device == "auto" and gpus)) and gpus < local_processes:
        raise InputError(f"--nproc {local_processes}: {gpus} CUDA device{'s' * (gpus != 1)} visible, and each "
                         "process needs its own (fewer processes, or --device cpu)")


def _stop(proc: subprocess.Popen) -> None:
    """The launcher stops its processes on SIGTERM; whatever is left after the grace is killed."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(STOP_SECONDS)
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # its session: the launcher and every process it started
    except (ProcessLookupError, PermissionError):
        pass
    proc.wait()


def _failure(logs: Path, nproc: int) -> tuple[str, int]:
    """(one line, exit code) of the first process that failed, from the launcher's summary and its stderr."""
    text = (logs / "torchrun.log").read_text(errors="replace")
    cause = re.search(r"Root Cause.*?rank\s*:\s*(\d+).*?exitcode\s*:\s*(-?\d+)", text, re.S)
    if cause is None:
        last = [ln.strip() for ln in text.splitlines() if ln.strip()]
        return f"train: the launcher failed: {last[-1] if last else 'no message'} (its log: {logs})", 3
    rank, code = int(cause[1]), int(cause[2])
    what = f"killed by signal {-code}" if code < 0 else ""
    for path in sorted(logs.glob(f"*/attempt_*/{rank}/stderr.log")):
        lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
        ours = [ln for ln in lines if ln.startswith("threedeg: ")]
        what = ours[-1].removeprefix("threedeg: ") if ours else lines[-1] if lines else what
    return (f"train: process {rank} of {nproc} failed (exit {code}): {what or 'no message'} (the processes' logs: "
            f"{logs})", 2 if code == 2 else 3)


def launch(entry: list[str], nproc: int, threads: int) -> int:
    """Run `python ENTRY` (`-m threedeg.train ARGS`, or a script and its arguments) in `nproc` processes; 0, or the
    failure's line and exit code. The launcher parses ENTRY too: no argument may abbreviate one of its options
    (`--nproc` would be taken for its `--nproc-per-node`)."""
    logs = Path(tempfile.mkdtemp(prefix=f"threedeg-train-{time.strftime('%Y%m%dT%H%M%S')}-"))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={nproc}",
           f"--log-dir={logs}", "--redirects=2", *entry]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}  # else the launcher sets 1 and says so
    with open(logs / "torchrun.log", "wb") as err:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stderr=err, env=env, start_new_session=True)
        try:
            code = proc.wait()
        except BaseException:  # Ctrl-C, SIGTERM: stop the processes before unwinding
            _stop(proc)
            shutil.rmtree(logs, ignore_errors=True)
            raise
    if code == 0:
        shutil.rmtree(logs, ignore_errors=True)
        return 0
    line, exit_code = _failure(logs, nproc)
    print(f"threedeg: {line}", file=sys.stderr)
    return exit_code
