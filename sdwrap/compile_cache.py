"""JAX's persistent compilation cache for the entry points.

Every run of `benchmarks/scene_attack.py` compiles the same steps again (CA and CA-SD about 40 s
on 2 CPU cores, a learned row's steps more), and so does each row the benchmark trains, each
`--resume` of `experiments/train.py` and `benchmarks/modes.py`. With the cache on, a later run
on the same machine loads them instead.

`enable()` puts the cache under the sdwrap cache root (`<cache_root>/jax`), bounded at
`MAX_BYTES` (least recently used entries evicted), unless the environment already names a
directory (`JAX_COMPILATION_CACHE_DIR`, JAX's own variable, which then wins) or turns it off
(`SDWRAP_COMPILE_CACHE=0`). It exports the directory, so processes the run spawns (a row
trained in a subprocess) share it. A damaged entry (a corrupt byte, a truncated file) is not
an error: JAX's reader warns and compiles again, and a failed write (a full disk) only warns
(`tests/test_compile_cache.py` injects both). The benchmarks that time compilation
(`train_speed.py`, `frenet_speed.py`) leave it off.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

ENV_SWITCH = "SDWRAP_COMPILE_CACHE"
ENV_DIR = "JAX_COMPILATION_CACHE_DIR"
MAX_BYTES = 2 << 30
# Compilations shorter than this are not worth a file: the cache holds the big steps only.
MIN_COMPILE_SECS = 1.0


def switched_off(variable: str) -> bool:
    """Whether the environment variable turns a default-on feature off (0, false, no, off)."""
    return os.environ.get(variable, "1").strip().lower() in ("0", "false", "no", "off")


def enable() -> Path | None:
    """Turn the cache on (see the module docstring); returns its directory, None when off."""
    if switched_off(ENV_SWITCH):
        return None
    path = Path(os.environ.get(ENV_DIR) or _default_directory()).expanduser()
    path.mkdir(parents=True, exist_ok=True)
    os.environ[ENV_DIR] = str(path)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECS)
    jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    return path


def _default_directory() -> Path:
    from sdwrap.training.data import cache_root

    return cache_root() / "jax"
