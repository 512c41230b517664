"""The entry points' persistent compilation cache: a later process loads what an earlier one
compiled, and a damaged entry or a failed write costs a compilation, never a wrong answer."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

# A child process: enable the cache as the entry points do, compile one function (every
# compilation cached, however short), print its value and the cache hits and misses.
CHILD = r"""
import json, sys
import jax, jax.numpy as jnp
from sdwrap import compile_cache
events = {}
jax.monitoring.register_event_listener(lambda e, **kw: events.__setitem__(e, events.get(e, 0) + 1))
where = compile_cache.enable()
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
if sys.argv[1] == "full_disk":
    from jax._src import lru_cache
    def no_space(self, key, value):
        raise OSError(28, "No space left on device")
    lru_cache.LRUCache.put = no_space

@jax.jit
def f(x):
    for i in range(20):
        x = jnp.sin(x) * 1.01 + jnp.cos(x * i)
    return x.sum()

value = float(f(jnp.linspace(0.0, 1.0, 64)))
print(json.dumps({
    "where": str(where) if where else None, "value": value,
    "hits": events.get("/jax/compilation_cache/cache_hits", 0),
    "misses": events.get("/jax/compilation_cache/cache_misses", 0),
}))
"""


def _child(tmp_path: Path, env: dict, mode: str = "plain") -> tuple[dict, str]:
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"} | env
    done = subprocess.run(
        [sys.executable, "-c", CHILD, mode], env=env, capture_output=True, text=True,
        cwd=tmp_path, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1]), done.stderr


def _entries(directory: Path) -> list[Path]:
    return [p for p in directory.iterdir() if p.name.endswith("-cache")]


@pytest.fixture
def env(tmp_path):
    return {"SDWRAP_CACHE": str(tmp_path / "root"), "SDWRAP_COMPILE_CACHE": "1"}


def test_a_second_process_loads_the_first_ones_compilation_from_the_cache_root(tmp_path, env):
    first, _ = _child(tmp_path, env)
    assert first["where"] == str(tmp_path / "root" / "jax")
    assert first["misses"] >= 1 and first["hits"] == 0
    assert _entries(tmp_path / "root" / "jax")
    second, _ = _child(tmp_path, env)
    assert second["hits"] >= 1 and second["misses"] == 0
    assert second["value"] == first["value"]


def test_a_directory_named_by_jax_own_variable_wins_and_the_switch_turns_it_off(tmp_path, env):
    named = tmp_path / "named"
    out, _ = _child(tmp_path, env | {"JAX_COMPILATION_CACHE_DIR": str(named)})
    assert out["where"] == str(named) and _entries(named)
    assert not (tmp_path / "root" / "jax").exists()
    off, _ = _child(tmp_path, env | {"SDWRAP_COMPILE_CACHE": "0"})
    assert off["where"] is None and off["hits"] == 0
    assert not (tmp_path / "root" / "jax").exists()


def test_corrupt_and_truncated_entries_are_compiled_again_with_the_same_answer(tmp_path, env):
    first, _ = _child(tmp_path, env)
    entries = _entries(tmp_path / "root" / "jax")
    for i, entry in enumerate(entries):
        data = bytearray(entry.read_bytes())
        if i % 2:
            data = data[: len(data) // 3]  # a write cut short
        else:
            data[len(data) // 2] ^= 0xFF  # one corrupt byte
        entry.write_bytes(bytes(data))
    again, stderr = _child(tmp_path, env)
    assert again["value"] == first["value"]
    assert again["hits"] == 0
    assert "Error reading persistent compilation cache entry" in stderr


def test_a_full_disk_when_writing_an_entry_warns_and_the_run_goes_on(tmp_path, env):
    out, stderr = _child(tmp_path, env, "full_disk")
    plain, _ = _child(tmp_path, env | {"SDWRAP_COMPILE_CACHE": "0"})
    assert out["value"] == plain["value"]
    assert not _entries(tmp_path / "root" / "jax")
    assert "No space left on device" in stderr
