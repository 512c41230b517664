"""The entry points' XLA:CPU scheduler choice (`sdwrap.xla_cpu`)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest

from sdwrap import xla_cpu

# A chain of six scatters, each into its own zero-filled base: XLA's concurrency-optimised
# scheduler starts every base early (all six live at once), the memory-minimising one as each
# scatter needs it. Prints the temporaries in units of one (N, n) array.
_PROBE = """
import json, os
from sdwrap import xla_cpu
changed = xla_cpu.configure()
import jax, jax.numpy as jnp
N, n = 20000, 64
def f(x, idx, w):
    for _ in range(6):
        x = jnp.tanh(jax.ops.segment_sum(x, idx, num_segments=N) @ w)
    return x
args = (jnp.ones((N, n)), jnp.zeros(N, jnp.int32), jnp.eye(n))
temp = jax.jit(f).lower(*args).compile().memory_analysis().temp_size_in_bytes
print(json.dumps([changed, os.environ.get("XLA_FLAGS", ""), temp / (N * n * 4)]))
"""


def _probe(**env_extra: str):
    drop = ("XLA_FLAGS", xla_cpu.ENV_SWITCH)
    env = {k: v for k, v in os.environ.items() if k not in drop} | env_extra
    out = subprocess.run(
        [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_the_memory_scheduler_keeps_fewer_scatter_bases_live():
    changed, flags, temp_memory = _probe()
    assert changed and flags == xla_cpu.FLAG
    off, flags_off, temp_default = _probe(**{xla_cpu.ENV_SWITCH: "0"})
    assert not off and flags_off == ""
    assert temp_memory < temp_default
    assert temp_memory <= 4.0  # a couple of bases at a time, not one per scatter


def test_a_scheduler_the_user_chose_is_kept():
    own = "--xla_cpu_enable_concurrency_optimized_scheduler=true --xla_cpu_enable_fast_math=false"
    assert xla_cpu.flags_with_memory_scheduler(own) == own
    other = "--xla_cpu_enable_fast_math=false"
    assert xla_cpu.flags_with_memory_scheduler(other) == f"{other} {xla_cpu.FLAG}"
    changed, flags, _ = _probe(XLA_FLAGS=own)
    assert not changed and flags == own


def test_too_late_warns_and_changes_nothing(monkeypatch):
    jax.block_until_ready(jnp.zeros(1))  # the backend has started in this process
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.delenv(xla_cpu.ENV_SWITCH, raising=False)
    with pytest.warns(UserWarning, match="already started"):
        assert not xla_cpu.configure()
    assert "XLA_FLAGS" not in os.environ
