"""The scene-attack benchmark's wall time against an earlier commit, side by side in one run.

    python benchmarks/scene_attack_speed.py [--baseline=HEAD~1] [--models=ca,ca_sd]
        [--max_scenes=2000] [--rounds=1] [--compile_cache=cold|warm]

Checks `--baseline` out into a temporary git worktree and runs `benchmarks/scene_attack.py
--table=main --nofigures --notrain_missing` from it and from this checkout, alternately
(`--rounds` times each, the baseline first), in fresh processes on the same scenes, the same
shard cache and the same runs, so that both see the same machine. Prints the wall seconds of
each (the whole process: data, compilation, search and evaluation), the benchmark's own
"s of evaluation", the speed-up, the load average before each run, and how far the two runs'
results differ (largest absolute difference of any number in results.csv, per column), which
is zero when a change only makes the same computation faster.

JAX's persistent compilation cache (`sdwrap.compile_cache`) is kept apart per side: `cold` (the
default) gives every run an empty one, so each compiles everything as on a fresh machine;
`warm` fills each side's own cache with one untimed run first, so the timed runs load their
compiled steps as a repeated benchmark run does. The machine's own cache is never read.
"""

from __future__ import annotations

import csv
import math
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from absl import app, flags

from sdwrap import huge_pages, xla_cpu

FLAGS = flags.FLAGS
flags.DEFINE_string("baseline", "HEAD~1", "the commit to compare against (any git revision)")
flags.DEFINE_list("models", ["ca", "ca_sd"], "rows (--models of scene_attack.py)")
flags.DEFINE_integer("max_scenes", 2000, "scenes (--max_scenes of scene_attack.py)")
flags.DEFINE_integer("rounds", 1, "runs of each side, alternating (the median is reported)")
flags.DEFINE_string("data", "sumo:", "--data of scene_attack.py")
flags.DEFINE_string("runs", "runs", "--runs of scene_attack.py (learned rows must be trained)")
flags.DEFINE_enum(
    "compile_cache", "cold", ["cold", "warm"],
    "cold: every run compiles from an empty compilation cache; warm: each side's cache is "
    "filled by one untimed run first",
)  # fmt: skip

ROOT = Path(__file__).resolve().parents[1]
_EVALUATION = re.compile(r"(\d+) s of evaluation")


def _run(tree: Path, out: Path, compile_cache: Path) -> tuple[float, float]:
    """(wall seconds, the benchmark's own evaluation seconds) of scene_attack.py in `tree`,
    with its compilation cache in `compile_cache`."""
    command = [
        sys.executable, "benchmarks/scene_attack.py", "--table=main", "--nofigures",
        "--notrain_missing", "--noprogress", f"--models={','.join(FLAGS.models)}",
        f"--max_scenes={FLAGS.max_scenes}", f"--data={FLAGS.data}",
        f"--runs={Path(FLAGS.runs).resolve()}", f"--output_dir={out}",
    ]  # fmt: skip
    env = {
        **os.environ,
        "PYTHONPATH": str(tree),  # the tree's own sdwrap, not the installed one
        "JAX_COMPILATION_CACHE_DIR": str(compile_cache),  # JAX's own variable: any commit reads it
    }
    began = time.perf_counter()
    done = subprocess.run(command, cwd=tree, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - began
    if done.returncode != 0:
        raise SystemExit(f"scene_attack.py failed in {tree}:\n{done.stderr[-3000:]}")
    found = _EVALUATION.findall(done.stdout)
    return wall, float(found[-1]) if found else math.nan


def _numbers(path: Path) -> dict[tuple[str, ...], dict[str, float]]:
    out = {}
    with path.open() as f:
        for row in csv.DictReader(f):
            key = (row["model"], row["variant"], row["setting"], row["reduce"])
            values = {}
            for k, v in row.items():
                try:
                    values[k] = float(v)
                except ValueError:
                    continue
            out[key] = values
    return out


def _largest_differences(a: Path, b: Path) -> dict[str, float]:
    first, second = _numbers(a), _numbers(b)
    if first.keys() != second.keys():
        raise SystemExit(
            f"the two runs wrote different rows: {sorted(first.keys() ^ second.keys())}"
        )
    worst: dict[str, float] = {}
    for key, values in first.items():
        for k, v in values.items():
            w = second[key].get(k, math.nan)
            if math.isfinite(v) or math.isfinite(w):
                worst[k] = max(worst.get(k, 0.0), abs(v - w))
    return worst


def main(argv):
    del argv
    commit = subprocess.run(
        ["git", "rev-parse", "--short", FLAGS.baseline], cwd=ROOT, capture_output=True, text=True,
        check=True,
    ).stdout.strip()  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="sdwrap-speed-") as scratch:
        scratch = Path(scratch)
        baseline = scratch / "baseline"
        subprocess.run(
            ["git", "worktree", "add", "--detach", str(baseline), commit], cwd=ROOT,
            capture_output=True, check=True,
        )  # fmt: skip
        shared = ROOT.parent / "shared"
        if shared.exists() and not (scratch / "shared").exists():
            (scratch / "shared").symlink_to(shared)  # the tests' and demos' ../shared
        try:
            times: dict[str, list[tuple[float, float, float]]] = {"baseline": [], "this": []}
            sides = (("baseline", baseline), ("this", ROOT))
            if FLAGS.compile_cache == "warm":
                for side, tree in sides:
                    _run(tree, scratch / f"{side}-warm-up", scratch / f"jax-{side}")
                    print(f"{side}: compilation cache filled", flush=True)
            for r in range(FLAGS.rounds):
                for side, tree in sides:
                    cache = scratch / (
                        f"jax-{side}" if FLAGS.compile_cache == "warm" else f"jax-{side}-{r}"
                    )
                    load = os.getloadavg()[0]
                    wall, evaluation = _run(tree, scratch / f"{side}-{r}", cache)
                    times[side].append((wall, evaluation, load))
                    print(f"round {r + 1} {side}: {wall:.0f} s wall ({evaluation:.0f} s of "
                          f"evaluation), load {load:.2f}", flush=True)  # fmt: skip
            differences = _largest_differences(
                scratch / "baseline-0" / "results.csv", scratch / "this-0" / "results.csv"
            )
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(baseline)], cwd=ROOT)
    base_wall = statistics.median(t[0] for t in times["baseline"])
    this_wall = statistics.median(t[0] for t in times["this"])
    base_eval = statistics.median(t[1] for t in times["baseline"])
    this_eval = statistics.median(t[1] for t in times["this"])
    print(
        f"\n# scene_attack.py --models={','.join(FLAGS.models)} --max_scenes={FLAGS.max_scenes}, "
        f"{os.cpu_count()} CPU cores, median of {FLAGS.rounds} run(s) each, "
        f"{FLAGS.compile_cache} compilation cache\n"
    )
    print("| | baseline " + commit + " | this checkout | speed-up |")
    print("|---|---|---|---|")
    print(f"| wall [s] | {base_wall:.0f} | {this_wall:.0f} | {base_wall / this_wall:.2f}x |")
    print(f"| evaluation [s] | {base_eval:.0f} | {this_eval:.0f} | {base_eval / this_eval:.2f}x |")
    changed = {k: v for k, v in differences.items() if v > 0}
    print(
        "\nresults: identical" if not changed else
        "\nresults: largest absolute differences " +
        ", ".join(f"{k} {v:.3g}" for k, v in sorted(changed.items()))
    )  # fmt: skip


if __name__ == "__main__":
    huge_pages.reexec()
    xla_cpu.configure()
    app.run(main)
