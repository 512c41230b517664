"""One writer per run directory: a lock file naming its holder.

Two trainings in one `--workdir` overwrite each other's checkpoints and metrics (Orbax's
temporary directories collide, a resumed second run logs every validation twice). The first run
creates `<workdir>/run.lock` exclusively, with its pid, host and start time, and removes it when
it ends; a second run refuses with the holder's pid and host. A lock left by a process that died
(same host, pid no longer running) is taken over with a message, so a `kill -9` never needs a
manual clean-up. A lock from another host cannot be checked and is never taken over.
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

LOCK_NAME = "run.lock"


class WorkdirLocked(RuntimeError):
    """Another live process holds the run directory."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, owned by another user
        return True
    return True


class WorkdirLock:
    """`with WorkdirLock(workdir):` holds `<workdir>/run.lock` for the duration."""

    def __init__(self, workdir: str | Path):
        self.path = Path(workdir) / LOCK_NAME
        self.held = False

    def _holder(self) -> dict | None:
        try:
            return json.loads(self.path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError):
            return {}  # torn or foreign content: treated as a stale lock below

    def acquire(self) -> None:
        mine = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time()}
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                holder = self._holder()
                if holder is None:
                    continue  # released between our open and our read
                pid, host = holder.get("pid"), holder.get("host")
                if host not in (None, mine["host"]):
                    raise WorkdirLocked(
                        f"{self.path.parent} is in use by pid {pid} on host {host} ({self.path}); "
                        "wait for it, choose another --workdir, or delete the lock if that run "
                        "is gone"
                    ) from None
                if isinstance(pid, int) and _alive(pid):
                    raise WorkdirLocked(
                        f"{self.path.parent} is in use by a running training (pid {pid} on "
                        f"{host}); wait for it to end or choose another --workdir"
                    ) from None
                print(f"taking over the stale lock {self.path} of pid {pid} (not running)")
                self.path.unlink(missing_ok=True)
                continue
            with os.fdopen(fd, "w") as file:
                json.dump(mine, file)
            self.held = True
            return
        raise WorkdirLocked(f"could not take {self.path}: another process keeps creating it")

    def release(self) -> None:
        if self.held:
            self.path.unlink(missing_ok=True)
            self.held = False

    def __enter__(self) -> WorkdirLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
