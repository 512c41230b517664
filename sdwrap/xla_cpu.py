"""XLA:CPU's memory-minimising scheduler for the entry points.

XLA:CPU orders a program's operations with a concurrency-optimised scheduler by default, which
starts independent operations early so that they can run side by side. On this kind of machine
(2 cores) that buys little and costs memory: in LaneGCN's paper-config inference at batch 32
it scheduled the zero-filled base of every LaneConv's scatter (seven of 21 MB) and the
broadcast zeros of its ReLUs near the start, so they stayed live through the whole forward pass
(XLA's buffer assignment: 390 MiB of temporaries; 193 MiB with the memory-minimising scheduler,
which runs them where they are used). XLA allocates a call's temporaries as one block, so the
process's peak resident memory falls by as much. `benchmarks/train_speed.py` measures the
effect on speed and memory (`--schedulers=memory,concurrency`).

`configure()` adds the flag to XLA_FLAGS. XLA reads that variable once, when JAX first starts
its CPU backend, so the entry points call it before any computation (it warns when it comes too
late). It leaves XLA_FLAGS alone where it already sets the scheduler, and does nothing with
`SDWRAP_XLA_MEMORY_SCHEDULER=0`.
"""

from __future__ import annotations

import os
import warnings

from sdwrap.compile_cache import switched_off

ENV_SWITCH = "SDWRAP_XLA_MEMORY_SCHEDULER"
OPTION = "xla_cpu_enable_concurrency_optimized_scheduler"
FLAG = f"--{OPTION}=false"


def flags_with_memory_scheduler(current: str) -> str:
    """XLA_FLAGS with the flag added, unless they already choose the scheduler."""
    if OPTION in current:
        return current
    return f"{current} {FLAG}".strip()


def _backend_started() -> bool:
    try:
        from jax._src import xla_bridge
    except ImportError:  # pragma: no cover - JAX moved its internals
        return False
    started = getattr(xla_bridge, "backends_are_initialized", None)
    return bool(started and started())


def configure() -> bool:
    """Ask XLA:CPU for the memory-minimising scheduler (see the module docstring); returns
    whether XLA_FLAGS changed."""
    if switched_off(ENV_SWITCH):
        return False
    current = os.environ.get("XLA_FLAGS", "")
    wanted = flags_with_memory_scheduler(current)
    if wanted == current:
        return False
    if _backend_started():
        warnings.warn(
            f"sdwrap.xla_cpu.configure: JAX's backend has already started, so {FLAG} does not "
            "take effect in this process; call it before the first JAX computation",
            stacklevel=2,
        )
        return False
    os.environ["XLA_FLAGS"] = wanted
    return True
