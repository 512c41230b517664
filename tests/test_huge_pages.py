"""The entry points' re-exec with glibc's huge-page tunable (`sdwrap.huge_pages`)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from sdwrap import huge_pages

needs_support = pytest.mark.skipif(
    not huge_pages.supported(), reason="no glibc >= 2.35 with transparent huge pages here"
)

# Prints what the process ended up with, after `reexec()`; the argv shows that the -c code and
# its arguments survive the exec.
_REPORT = (
    "import json, os, sys; from sdwrap import huge_pages; huge_pages.reexec(); "
    "print(json.dumps([os.environ.get('GLIBC_TUNABLES'), sys.argv[1:], os.getpid()]))"
)


def _env(**extra: str) -> dict[str, str]:
    """This process's environment without the tunables or the switch, plus `extra`."""
    drop = (huge_pages.TUNABLES, huge_pages.ENV_SWITCH)
    return {k: v for k, v in os.environ.items() if k not in drop} | extra


def _run(env_extra: dict[str, str], *args: str):
    proc = subprocess.Popen(
        [sys.executable, "-c", _REPORT, *args],
        env=_env(**env_extra),
        stdout=subprocess.PIPE,
        text=True,
    )
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0
    tunables, argv, pid = json.loads(out.strip().splitlines()[-1])
    return tunables, argv, pid == proc.pid


@needs_support
def test_reexec_adds_the_tunable_once_and_keeps_the_command_line_and_the_pid():
    tunables, argv, same_pid = _run({}, "--flag=1", "x")
    assert tunables == huge_pages.TUNABLE
    assert argv == ["--flag=1", "x"]
    assert same_pid  # exec, not a child: signals and kill tests reach the run itself


@needs_support
def test_reexec_keeps_other_tunables_and_honours_the_switch():
    other = "glibc.malloc.arena_max=4"
    tunables, _, _ = _run({huge_pages.TUNABLES: other})
    assert tunables == f"{other}:{huge_pages.TUNABLE}"
    tunables, _, _ = _run({"SDWRAP_HUGE_PAGES": "0"})
    assert tunables is None
    # Already set (by the user, or by the first exec): no second exec.
    tunables, _, _ = _run({huge_pages.TUNABLES: "glibc.malloc.hugetlb=0"})
    assert tunables == "glibc.malloc.hugetlb=0"


_FAULTS = """
import resource, jax, jax.numpy as jnp
x = jnp.ones((2048, 4096), jnp.float32)
f = jax.jit(lambda x: jnp.sum(jnp.tanh(x @ x.T) @ x))
f(x).block_until_ready()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    f(x).block_until_ready()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@needs_support
def test_the_tunable_cuts_the_page_faults_of_a_call_with_large_temporaries():
    """What the module is for: XLA maps a call's large temporaries afresh every time; with the
    tunable their pages fault in 2 MiB at a time (on this machine about 46 k -> 4 k faults for
    5 calls with 32 MiB of temporaries each)."""

    def faults(tunables: str | None) -> int:
        env = _env(**({huge_pages.TUNABLES: tunables} if tunables else {}))
        done = subprocess.run(
            [sys.executable, "-c", _FAULTS], env=env, capture_output=True, text=True, timeout=300
        )
        assert done.returncode == 0, done.stderr[-2000:]
        return int(done.stdout.strip().splitlines()[-1])

    plain, huge = faults(None), faults(huge_pages.TUNABLE)
    assert huge * 4 < plain, (plain, huge)


def test_the_tunables_string_is_joined_with_colons():
    assert huge_pages.tunables_with_huge_pages("") == huge_pages.TUNABLE
    assert huge_pages.tunables_with_huge_pages("a=1") == f"a=1:{huge_pages.TUNABLE}"
