"""Preprocessing throughput of `python -m sdwrap.data` on Argoverse 2-format input, per core.

    python benchmarks/data_speed.py [--path=../shared/data/av2/motion_forecasting]
        [--copies=400] [--workers=1,2] [--dataset_size=250000]

The shared sample holds one Argoverse 2 motion-forecasting scenario, so the input is that
scenario's folder linked `--copies` times into a temporary directory (each copy its own
scenario folder, as in AV2's `train/`); every copy costs what a real scenario of its size costs.

Two tables:
  stages   milliseconds per scenario of each step of one worker's job, timed in this process
           over the copies: read (parquet tracks and the JSON map, `sources.load_unit`), scene
           (`build_scene`: resampling, frames, validation), centrelines (`find_centrelines`),
           label (scene mix and the exact on-road check of the TV future) and encode (the
           shard record: msgpack, CRC);
  runs     `shards.preprocess` end to end, writing shards, per `--workers` value: first on as
           many scenarios as workers (the start-up: spawning the workers, each importing jax),
           then on all the copies, each in a fresh output directory. The steady rate is the
           extra scenarios over the extra time, so the start-up, which a full dataset pays
           once, does not count against it; from it the projected hours for `--dataset_size`
           scenarios (Argoverse 2: 200k train, 25k val, 25k test) on this machine and on a
           16-core one, assuming the per-worker rate holds.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
from absl import app, flags

from sdwrap import console, huge_pages, xla_cpu
from sdwrap.centrelines import find_centrelines
from sdwrap.data import shards, sources
from sdwrap.scene import build_scene

FLAGS = flags.FLAGS
flags.DEFINE_string(
    "path",
    str(Path(__file__).resolve().parents[2] / "shared/data/av2/motion_forecasting"),
    "an Argoverse 2 motion-forecasting folder (scenario folders inside)",
)
flags.DEFINE_integer("copies", 400, "scenario folders to make from the sample (links)")
flags.DEFINE_list("workers", ["1", "2"], "worker counts of the end-to-end runs")
flags.DEFINE_integer("dataset_size", 250_000, "scenarios the projection is for")


def linked_copies(source: Path, copies: int, into: Path) -> Path:
    """`copies` scenario folders, each linking the files of every scenario folder of `source`."""
    folders = sorted(p for p in source.iterdir() if p.is_dir())
    if not folders:
        raise app.UsageError(f"--path={source}: no scenario folders inside")
    root = into / "scenarios"
    for i in range(copies):
        original = folders[i % len(folders)]
        copy = root / f"{original.name[:-6]}{i:06d}"
        copy.mkdir(parents=True)
        for file in original.iterdir():
            (copy / file.name).symlink_to(file.resolve())
    return root


def stage_times(root: Path) -> dict[str, float]:
    """Seconds per scenario of each stage, summed over every unit of `root`."""
    totals = dict.fromkeys(("read", "scene", "centrelines", "label", "encode"), 0.0)
    count = 0
    for unit in sources.list_units("av2", str(root)):
        began = time.perf_counter()
        scenarios = list(sources.load_unit("av2", str(root), unit, sources.SkipCounter()))
        totals["read"] += time.perf_counter() - began
        for scenario in scenarios:
            t0 = time.perf_counter()
            scene = build_scene(scenario)
            t1 = time.perf_counter()
            lines = find_centrelines(scene)
            t2 = time.perf_counter()
            shards.classify_tv_future(scene, lines)
            shards.tv_future_on_road(scenario, np.asarray(scene.future_valid).shape[1])
            t3 = time.perf_counter()
            record = shards.make_record(scenario)  # the same three stages again, untimed
            t4 = time.perf_counter()
            shards.encode_record(record)
            t5 = time.perf_counter()
            totals["scene"] += t1 - t0
            totals["centrelines"] += t2 - t1
            totals["label"] += t3 - t2
            totals["encode"] += t5 - t4
            count += 1
    return {stage: seconds / max(count, 1) for stage, seconds in totals.items()}


def main(argv) -> None:
    del argv
    with tempfile.TemporaryDirectory(prefix="data_speed_") as tmp:
        root = linked_copies(Path(FLAGS.path), FLAGS.copies, Path(tmp))
        # The first pass warms imports and caches; the second is the one reported.
        stage_times(root)
        stages = stage_times(root)
        total = sum(stages.values())
        print(f"stages, ms per scenario ({FLAGS.copies} scenarios, one process)")
        print(f"  {'stage':<12} {'ms':>8} {'share':>7}")
        for stage, seconds in stages.items():
            print(f"  {stage:<12} {1e3 * seconds:8.2f} {100 * seconds / total:6.1f}%")
        print(f"  {'total':<12} {1e3 * total:8.2f}")

        print(f"\nruns: shards.preprocess end to end ({FLAGS.copies} scenarios)")
        header = ("workers", "start-up s", "all s", "scen/s", "per worker", "h here", "h 16 cores")
        print("  " + " ".join(f"{h:>11}" for h in header))
        for workers in (int(w) for w in FLAGS.workers):
            start_up = _preprocess_seconds(root, Path(tmp) / f"start-{workers}", workers, workers)
            seconds = _preprocess_seconds(root, Path(tmp) / f"out-{workers}", workers)
            if seconds - start_up < 1.0:
                # The start-up's own variation would be most of the difference.
                print(f"  {workers:>11} {start_up:>11.1f} {seconds:>11.1f}  too few scenarios")
                continue
            rate = (FLAGS.copies - workers) / (seconds - start_up)
            per_worker = rate / workers
            here = FLAGS.dataset_size / rate / 3600
            sixteen = FLAGS.dataset_size / (16 * per_worker) / 3600
            row = (workers, f"{start_up:.1f}", f"{seconds:.1f}", f"{rate:.1f}", f"{per_worker:.1f}")
            print("  " + " ".join(f"{v:>11}" for v in (*row, f"{here:.2f}", f"{sixteen:.2f}")))


def _preprocess_seconds(root: Path, out: Path, workers: int, max_scenarios: int = 0) -> float:
    began = time.perf_counter()
    shards.preprocess(
        "av2", str(root), out, workers=workers, max_scenarios=max_scenarios, progress=False
    )
    return time.perf_counter() - began


if __name__ == "__main__":
    huge_pages.reexec()
    xla_cpu.configure()
    console.quiet_libraries()
    app.run(main)
