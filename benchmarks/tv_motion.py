"""How the TVs of each source move, on the records the benchmark and training read.

    python benchmarks/tv_motion.py [--data=sumo:free_flow,sumo:city,av2_sensor:DIR,commonroad:DIR]
        [--split=val] [--max_scenes=500]

Per source, over its first `--max_scenes` records of `--split` (a real sample without split
folders is read whole, `--split=all` there): the TV's speed over the last second of its history
(the distance between the positions 1 s apart, so that tracking noise does not count as speed)
as a mean, a median and shares in speed bins, the distance from the TV's current position to its
last valid ground-truth waypoint, and the agents and lanes a scene holds. A model trained on
one source predicts the speeds it was trained on (the README's section on the city preset), so
this is the first table to read before quoting a transfer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from absl import app, flags

from sdwrap import console, huge_pages, xla_cpu
from sdwrap.data import sources
from sdwrap.data.loader import ShardReader
from sdwrap.data.motion import SPEED_BINS_MPS, tv_motion
from sdwrap.data.records import stack_records
from sdwrap.training.data import evaluation_shards

_SHARED = Path(__file__).resolve().parents[2] / "shared/data"

FLAGS = flags.FLAGS
flags.DEFINE_list(
    "data",
    [
        "sumo:free_flow",
        "sumo:city",
        f"av2_sensor:{_SHARED / 'av2/sensor_logs'}",
        f"commonroad:{_SHARED / 'commonroad_ngsim'}",
    ],
    "SOURCE:PATH of each row",
)
flags.DEFINE_string("split", "val", "split of a generated source (sumo); real samples: all")
flags.DEFINE_integer("max_scenes", 500, "records per source (its first ones)")


def source_motion(data: str, split: str, max_scenes: int) -> dict:
    reader = ShardReader(evaluation_shards(data, split, max_scenes, progress=False))
    scene = stack_records([reader[i] for i in range(min(max_scenes, len(reader)))]).example.scene
    return tv_motion(
        scene.agent_xy, scene.agent_valid, scene.future_xy, scene.future_valid,
        scene.agent_mask, scene.lane_mask,
    )  # fmt: skip


def main(argv) -> None:
    del argv
    bins = [
        f"{lo:g}-{hi:g}" if np.isfinite(hi) else f">{lo:g}"
        for lo, hi in zip(SPEED_BINS_MPS[:-1], SPEED_BINS_MPS[1:], strict=True)
    ]
    print(
        "| data | scenes | speed mean / median [m/s] | "
        + " | ".join(f"{b} m/s [%]" for b in bins)
        + " | future end [m] | agents | lanes |"
    )
    print("|---" * (6 + len(bins)) + "|")
    for data in FLAGS.data:
        source, _, path = data.partition(":")
        name = f"{source}:{Path(path).name}" if sources.SOURCES[source].needs_path else data
        generated = sources.SOURCES[source].split_size is not None  # sumo: splits of its own
        split = FLAGS.split if generated or FLAGS.split == "all" else "all"
        m = source_motion(data, split, FLAGS.max_scenes)
        shares = " | ".join(f"{x:.1f}" for x in m["shares"])
        print(
            f"| {name} {split} | {m['scenes']} | {m['speed_mean']:.2f} / {m['speed_median']:.2f} "
            f"| {shares} | {m['travel_mean']:.1f} | {m['agents_mean']:.1f} | "
            f"{m['lanes_mean']:.1f} |",
            flush=True,
        )


if __name__ == "__main__":
    huge_pages.reexec()
    xla_cpu.configure()
    console.quiet_libraries()
    app.run(main)
