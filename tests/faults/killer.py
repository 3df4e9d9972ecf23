"""Run ``inhand ARGS`` and SIGKILL it just before its N-th change to the file system below a
watched folder: ``python -m tests.faults.killer ARGS`` with ``INHAND_KILL_WATCH`` (the folder),
``INHAND_KILL_AT`` (N, 1-based; 0 = never, only log) and ``INHAND_KILL_LOG`` (a file outside
the folder that gets one line per change, the last one being the change the kill came before).

Why events and not timers: between two changes the files do not change, so a kill anywhere
between change N-1 and change N leaves what a kill just before change N leaves; killing before
each change in turn reaches every state on disk a SIGKILL can leave, without the timing luck
of a timer (most of a short command's wall time is imports). A change is what Python's audit
hooks report: an ``open`` for writing or creating, ``os.rename`` / ``os.replace``,
``os.remove``, ``os.rmdir``, ``os.mkdir``, ``os.link``, ``shutil.rmtree`` below the folder,
and the ``ctypes`` look-up of ``renameat2`` (the exchange of ``common.atomic``, called right
after it; foreign calls themselves are not audited). The bytes written into an open file are
not events: a kill mid-write leaves the same kind of state (a partial temporary) as a kill
just after its ``open``. Changes made by C libraries (HDF5) are not seen either.
"""

from __future__ import annotations

import os
import signal
import sys

_WRITE = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_TRUNC | os.O_APPEND
_CHANGES = {"os.rename", "os.remove", "os.rmdir", "os.mkdir", "os.link", "shutil.rmtree"}


def _path(arg, dir_fd) -> str | None:
    """Absolute path of an audited path argument (relative to ``dir_fd`` where one is given)."""
    if isinstance(arg, int) or arg is None:
        return None
    name = os.fsdecode(arg)
    if isinstance(dir_fd, int) and dir_fd >= 0 and not os.path.isabs(name):
        try:
            return os.path.join(os.readlink(f"/proc/self/fd/{dir_fd}"), name)
        except OSError:
            return None
    return os.path.abspath(name)


def _paths(event: str, args: tuple) -> list[str]:
    """The watched-relevant paths an audit event changes (empty: not a change)."""
    if event == "open":
        flags = args[2] if len(args) > 2 and isinstance(args[2], int) else 0
        mode = args[1] if isinstance(args[1], str) else ""
        return [_path(args[0], None)] if flags & _WRITE or any(c in mode for c in "wax+") else []
    if event in ("os.rename", "os.link"):
        return [_path(args[0], args[2]), _path(args[1], args[3])]
    if event in ("os.remove", "os.rmdir", "os.mkdir"):
        return [_path(args[0], args[-1])]
    if event == "shutil.rmtree":
        return [_path(args[0], args[1] if len(args) > 1 else None)]
    return []


def install(watch: str, kill_at: int, log_path: str) -> None:
    """Add the audit hook that logs changes below ``watch`` and kills before the ``kill_at``-th."""
    watch = os.path.abspath(watch).rstrip("/") + "/"
    log = open(log_path, "a", buffering=1)  # before the hook: its own open is not counted
    count = 0
    busy = False

    def hook(event: str, args: tuple) -> None:
        nonlocal count, busy
        if busy or (event != "open" and event not in _CHANGES and event != "ctypes.dlsym"):
            return
        busy = True
        try:
            if event == "ctypes.dlsym":  # foreign calls are not audited; the look-up is
                hit = ["renameat2"] if len(args) > 1 and args[1] == "renameat2" else []
            elif event == "os.mkdir" and os.path.isdir(_path(args[0], args[-1]) or ""):
                hit = []  # mkdir(exist_ok=True) of a folder that is there changes nothing
            else:
                hit = [p for p in _paths(event, args) if p and (p + "/").startswith(watch)]
            if hit:
                count += 1
                log.write(f"{count} {event} {' '.join(hit)}\n")
                if count == kill_at:
                    log.flush()
                    os.kill(os.getpid(), signal.SIGKILL)
        finally:
            busy = False

    sys.addaudithook(hook)


def main(argv: list[str]) -> int:
    install(os.environ["INHAND_KILL_WATCH"], int(os.environ.get("INHAND_KILL_AT", "0")),
            os.environ["INHAND_KILL_LOG"])
    from eval.cli import main as cli_main

    return cli_main(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))


def run(args: list[str], *, watch, at: int, log, timeout: float = 600) -> tuple[int, list[str]]:
    """``inhand ARGS`` in a child killed just before its ``at``-th change below ``watch``
    (0: not killed); its return code (``-9`` when killed) and the changes it logged."""
    import subprocess
    from pathlib import Path

    from tests.faults.util import REPO

    Path(log).unlink(missing_ok=True)
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1",
           "INHAND_KILL_WATCH": str(watch), "INHAND_KILL_AT": str(at), "INHAND_KILL_LOG": str(log)}
    proc = subprocess.run([sys.executable, "-m", "tests.faults.killer", *args], cwd=REPO, env=env,
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=timeout)
    assert proc.returncode in (0, -signal.SIGKILL), proc.stderr.decode()[-2000:]
    lines = Path(log).read_text().splitlines() if Path(log).exists() else []
    return proc.returncode, lines
