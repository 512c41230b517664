"""Train (or, for the parameter-free baselines, evaluate) a motion predictor.

    python experiments/train.py --model=mpp_sd [--config=small|paper] [--epochs=N]
        [--batch_size=N] [--workdir=runs/mpp_sd] [--resume] [--max_steps=N]
    python experiments/train.py --model=ca_sd [--data=av2:DIR] [--max_scenarios=N]

Baselines (ca, ca_sd: constant acceleration, Cartesian and along every centreline) are
evaluated on --split of --data, from its cached shards as the learned rows are. Learned models
(lane_scorer; lanegcn and mpp with the _sd, _do and _nh variants) train on the train split of
--data and validate on its val split (a source's train/ and val/ folders, else a hash split of
its logs by --val_fraction: `sdwrap.data.splits`; preprocessed into cached shards on first use)
with their default budgets (`sdwrap.zoo.TRAIN_CONFIGS`; the hour-long budget with
--config=reproduce, the paper's schedule with --config=paper), validate after every epoch,
checkpoint to --workdir, continue an interrupted run with --resume, and end with a short report
on original and perturbed val scenes.
"""

from __future__ import annotations

import json
from pathlib import Path

from absl import app, flags

from sdwrap import attack, compile_cache, console, huge_pages, report, xla_cpu, zoo
from sdwrap.data import sources
from sdwrap.data.shards import ShardReader
from sdwrap.data.splits import SplitConfig
from sdwrap.disk import NoSpaceError
from sdwrap.evaluate import BASELINES, evaluate_baseline_records
from sdwrap.training import CheckpointError, distributed
from sdwrap.training.data import prepared_shards
from sdwrap.training.lock import WorkdirLocked

FLAGS = flags.FLAGS
_SHARED_AV2 = Path(__file__).resolve().parents[2] / "shared" / "data" / "av2" / "motion_forecasting"
flags.DEFINE_enum(
    "model",
    "ca_sd",
    BASELINES + zoo.LEARNED,
    "which model to train or evaluate",
)
flags.DEFINE_enum(
    "config", "small", list(zoo.CONFIGS),
    "model size and training budget: small (the CPU default, <= 30 min), reproduce (the small "
    "model for up to an hour, the benchmark's --config=reproduce rows; runs/reproduce/<model>), "
    "paper (the paper's model and schedule, for accelerators; runs/paper/<model>)",
)  # fmt: skip
flags.DEFINE_string(
    "data",
    "sumo:",
    "data source, SOURCE:PATH: sumo: (the embedded default, simulated into cached shards on "
    "first use: its preset sumo:city, at city speeds with standing TVs; sumo:free_flow, sparse "
    "traffic at the limit, the default before 2026-12-25), "
    "av2:DIR (e.g. "
    f"av2:{_SHARED_AV2}), commonroad:DIR, ...; the "
    "sources: " + sources.describe_sources(),
)
flags.DEFINE_string(
    "split", "val",
    "the split a baseline is evaluated on: train, val, test (a source's folders, else the hash "
    "split of --val_fraction) or all (the whole source, e.g. a small real sample)",
)  # fmt: skip
flags.DEFINE_integer(
    "max_scenarios", 0, "use at most this many scenarios (of each split, for training; 0: all)"
)
flags.DEFINE_float(
    "val_fraction",
    0.1,
    "a source without train/ and val/ folders is split by a hash of its logs' names: this share "
    "of them validates (the embedded SUMO data has splits of its own)",
)
flags.DEFINE_integer("batch_size", 0, "scenes per batch (0: the model's default; 32 for baselines)")
flags.DEFINE_string("report", "", "write the metrics as JSON to this file")
flags.DEFINE_integer("epochs", 0, "training epochs (0: the model's default)")
flags.DEFINE_float("learning_rate", 0.0, "base learning rate (0: the model's default)")
flags.DEFINE_string(
    "runs",
    str(zoo.DEFAULT_RUNS),
    "the runs root: the default --workdir is under it, and the lane scorer whose prior the SD "
    "rows validate with and the Cartesian row the report compares with are read from it",
)
flags.DEFINE_string("workdir", "", "checkpoints and logs (default: <runs>/<model>)")
flags.DEFINE_bool("resume", False, "continue the run in --workdir from its newest checkpoint")
flags.DEFINE_integer("max_steps", 0, "stop after this many training steps in total (0: all)")
flags.DEFINE_integer(
    "eval_every", 0, "also validate every this many steps inside an epoch (0: per epoch only)"
)
flags.DEFINE_bool("progress", True, "progress bars")
flags.DEFINE_bool(
    "multihost",
    False,
    "this is one process of a multi-process run (jax.distributed): coordinator, process "
    "count and id from JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID or the "
    "cluster (Slurm, Open MPI, ...)",
)
flags.DEFINE_integer(
    "report_scenes",
    64,
    "after training a predictor, evaluate it on this many val scenes, "
    "original and perturbed, beside its Cartesian counterpart or CA (0: skip)",
)
flags.DEFINE_enum(
    "attack_convention", attack.DEFAULT_CONVENTION, list(attack.CONVENTIONS),
    "pseudo ground truth of the report's attacks (see benchmarks/scene_attack.py)",
)  # fmt: skip


def train_learned(name: str) -> dict[str, float]:
    overrides = {}
    for field in ("epochs", "batch_size", "learning_rate", "max_steps", "eval_every"):
        if getattr(FLAGS, field):
            overrides[field] = getattr(FLAGS, field)
    workdir = FLAGS.workdir or zoo.run_dir(name, FLAGS.runs, FLAGS.config)
    out, val_reader, prior = zoo.train_named(
        name,
        data=FLAGS.data,
        runs=FLAGS.runs,
        config=FLAGS.config,
        workdir=workdir,
        resume=FLAGS.resume,
        max_scenarios=FLAGS.max_scenarios,
        progress=FLAGS.progress,
        split_config=SplitConfig(val_fraction=FLAGS.val_fraction),
        **overrides,
    )
    print(f"\ntrained {name}: step {out['step']} (epoch {out['epoch']}), checkpoints in {workdir}")
    if name != "lane_scorer" and FLAGS.report_scenes:
        perturbed_report(name, workdir, val_reader, prior)
    return out["val"]


def perturbed_report(name: str, workdir, reader: ShardReader, prior) -> None:
    """The report on the first `--report_scenes` val scenes, beside the Cartesian counterpart if
    that is trained, else beside CA."""
    family, _, _ = zoo.parse_model_name(name)
    rival_trained = zoo.trained(family, FLAGS.runs, FLAGS.config)
    rivals = [family] if name != family and rival_trained else ["ca"]
    entries = [zoo.entry(name, reader, FLAGS.runs, config=FLAGS.config, workdir=workdir)]
    entries += [zoo.entry(r, reader, FLAGS.runs, config=FLAGS.config) for r in rivals]
    print(report.perturbed_report(entries, reader, prior, FLAGS.report_scenes,
                                  progress=FLAGS.progress,
                                  convention=FLAGS.attack_convention))  # fmt: skip


def main(argv):
    del argv
    if FLAGS.multihost:  # before anything touches a device
        distributed.initialize()
    if FLAGS.model in zoo.LEARNED:
        try:
            summary = train_learned(FLAGS.model)
        except (WorkdirLocked, NoSpaceError, CheckpointError) as error:
            # Said in full by the message; a traceback would only bury it.
            raise SystemExit(f"error: {error}") from None
    else:
        # The split's cached shards, built on first use, hold the scenes: the same scenes,
        # centrelines and split as the learned rows validate on.
        try:
            directory = prepared_shards(
                FLAGS.data,
                FLAGS.split,
                max_scenarios=FLAGS.max_scenarios,
                split_config=SplitConfig(val_fraction=FLAGS.val_fraction),
                progress=FLAGS.progress,
            )
        except ValueError as error:  # an empty split, an unknown source: said in full
            raise SystemExit(f"error: {error}") from None
        summary = evaluate_baseline_records(
            FLAGS.model, ShardReader(directory), batch_size=FLAGS.batch_size or 32,
            progress=FLAGS.progress,
        )  # fmt: skip
    print(f"\n| metric ({FLAGS.model}, val) | value |\n|---|---|")
    for key, value in summary.items():
        print(f"| {key} | {value:.3f} |")
    if FLAGS.report:
        Path(FLAGS.report).write_text(json.dumps({"model": FLAGS.model, **summary}, indent=2))


if __name__ == "__main__":
    huge_pages.reexec()
    xla_cpu.configure()
    console.quiet_libraries()
    compile_cache.enable()
    app.run(main)
