"""Transparent huge pages for the buffers XLA's CPU runtime allocates on every call.

XLA:CPU allocates a jitted call's temporaries afresh each time (LaneGCN's small train step at
batch 32: one block of 557 MiB a step). glibc maps a block that large from the kernel and
unmaps it when freed, so every step faults all of its pages in again, 4 KiB at a time: 143 k
page faults and 0.33 s of system time per LaneGCN step on 2 cores, a third of the step's CPU
time (MultiPath++'s step: 28 k and 0.07 s). glibc's `glibc.malloc.hugetlb=1` tunable has malloc
advise transparent huge pages on its mappings, 2 MiB a fault. Measured on 2 cores
(2026-12-24, `benchmarks/train_speed.py`, alternating): LaneGCN's train step 51-63 ->
94-105 samples/s, MultiPath++'s training loop 7.8 -> 10.9 steps/s, LaneGCN's first epoch
1.74 -> 2.51 steps/s.

glibc reads its tunables once, at process start, so the entry points call `reexec()` first:
it runs the same command line again with the tunable added to GLIBC_TUNABLES (processes the
run spawns inherit it). It does nothing where it cannot help or is not wanted: not Linux, not
glibc 2.35 or later, transparent huge pages set to "never", the tunable already set, or
`SDWRAP_HUGE_PAGES=0`.
"""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path

from sdwrap.compile_cache import switched_off

ENV_SWITCH = "SDWRAP_HUGE_PAGES"
TUNABLES = "GLIBC_TUNABLES"
TUNABLE = "glibc.malloc.hugetlb=1"
_THP_MODE = Path("/sys/kernel/mm/transparent_hugepage/enabled")
_MIN_GLIBC = (2, 35)


def supported() -> bool:
    """Whether this process's platform can take the tunable (see the module docstring)."""
    if sys.platform != "linux":
        return False
    libc, version = platform.libc_ver()
    try:
        numbers = tuple(int(p) for p in version.split(".")[:2])
    except ValueError:
        return False
    if libc != "glibc" or numbers < _MIN_GLIBC:
        return False
    try:
        return "[never]" not in _THP_MODE.read_text()
    except OSError:
        return False


def wanted() -> bool:
    """Supported, not switched off, and not yet in this process's tunables."""
    if switched_off(ENV_SWITCH):
        return False
    current = os.environ.get(TUNABLES, "")
    return "glibc.malloc.hugetlb" not in current and supported()


def tunables_with_huge_pages(current: str) -> str:
    """GLIBC_TUNABLES with the tunable added to what it already holds (colon-separated)."""
    return f"{current}:{TUNABLE}" if current else TUNABLE


def reexec() -> None:
    """Run this process's command line again with the tunable, if `wanted()`; returns only
    when it is not (or in the process that already has it)."""
    if not wanted():
        return
    env = dict(os.environ)
    env[TUNABLES] = tunables_with_huge_pages(env.get(TUNABLES, ""))
    sys.stdout.flush()
    sys.stderr.flush()
    # orig_argv keeps the interpreter's own options (-m module, -c code, -X ...).
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
