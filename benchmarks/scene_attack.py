"""The paper's tables on original and scene-attack-perturbed scenes.

    python benchmarks/scene_attack.py [--models=ca,ca_sd,lanegcn,...] [--table=main|ablation|all]
        [--data=sumo:] [--split=val] [--max_scenes=N] [--config=reproduce|small] [--quick]
        [--output_dir=DIR]

The default rows are all of the paper's: CA, CA-SD and LaneGCN / MultiPath++ with their SD, DO
and NH variants. A learned row comes from the newest checkpoint in `<runs>/reproduce/<name>`;
one with no checkpoint is trained with its default budget, `--config=reproduce`, on the
embedded SUMO train split (`--train_missing`; each takes up to about an hour on 2 cores), or
skipped with `--quick`.
`--config=small` takes the main job's budget (`<runs>/<name>`, up to about half an hour a row).
The plan (which rows train, about how long) is printed first; the rows that are ready are
evaluated first and each trained row as soon as it is trained, the tables and files rewritten
each time.
LaneGCN rows apply the temperature fitted for that checkpoint (`runs/<name>/calibration.json`,
`sdwrap.calibration`); a trained run without one is resumed to fit it. A learned row's output
modes are ranked by the endpoint error each would have under the row's own mixture
(`--ranking`; the README's ranking section).

Table I: original scenes, minADE / minFDE / ORP / MR1 / MIED, for K-hat = 6 (Cartesian models
and the SD models with greedy sampling, GS) and K-hat = N * 6 (SD, every candidate). Table II:
per perturbation (smooth turn, double turn, ripple road), minADE / ORP / MR1; scene-attack's
worst case per scene over the 18 signed powers, then again as the mean over powers. The
ablation table (`--table=ablation`): every aggregation variant of every SD model on original
scenes (the paper's appendix). GS and LS use the lane scorer's prior, trained first with its
default budget when `runs/lane_scorer` has no checkpoint (`--train_missing`).

Writes <output_dir>/tables.md, results.csv, results.json, fig3_perturbations.png (one scene,
original and the three perturbations) and qualitative.png (predictions on it).
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

import jax
from absl import app, flags

from sdwrap import (
    attack,
    benchmark,
    breakdown,
    compile_cache,
    console,
    huge_pages,
    report,
    xla_cpu,
    zoo,
)
from sdwrap.data import sources
from sdwrap.data.shards import ShardReader
from sdwrap.training.data import canonical_data, evaluation_shards, prepared_shards

FLAGS = flags.FLAGS
flags.DEFINE_list(
    "models",
    list(zoo.BASELINES + zoo.PREDICTORS),
    f"rows, from {', '.join(zoo.BASELINES + zoo.PREDICTORS)}",
)
flags.DEFINE_enum("table", "all", ["main", "ablation", "all"], "which tables")
flags.DEFINE_string(
    "data",
    "sumo:",
    "SOURCE:PATH to evaluate on (default sumo:, the embedded data); the sources: "
    + sources.describe_sources(),
)
flags.DEFINE_string(
    "split",
    "val",
    "train, val or test (sdwrap.data.splits: a source's train/ val/ test/ folders, else a hash "
    "split of its logs), or all: a source read whole, for transfer",
)
flags.DEFINE_integer(
    "max_scenes", 0,
    "evaluate at most this many scenes (0: all): the first ones of the embedded SUMO data; of a "
    "dataset in files or logs a sample across all of them (--sample_seed), the only scenes "
    "preprocessed",
)  # fmt: skip
flags.DEFINE_integer("sample_seed", 0, "seed of the --max_scenes sample of a dataset's units")
flags.DEFINE_integer("batch_size", 16, "scenes per jitted batch (x 18 powers per attack)")
flags.DEFINE_integer("workers", 2, "processes for the centreline search on perturbed maps")
flags.DEFINE_string("runs", str(zoo.DEFAULT_RUNS), "where trained runs live")
flags.DEFINE_enum(
    "config", "reproduce", [c for c in zoo.CONFIGS if c != "paper"],
    "the learned rows' budget: reproduce (the default, up to an hour a row on 2 CPU cores; "
    "<runs>/reproduce/<name>) or small (the main job's, <= 30 min a row; <runs>/<name>)",
)  # fmt: skip
flags.DEFINE_enum(
    "ranking", zoo.DEFAULT_RANKING, list(zoo.RANKINGS),
    "how a learned row's output modes are ranked (MR1, SOR and HOR take its top one; ORP "
    "weighs by it): expected_error, least first the endpoint error each mode would have under "
    "the row's own mixture (`aggregate.rank_by_expected_error`); hit_probability, the row's own "
    "probability of ending within 2 m of each mode (`aggregate.rank_by_hit_probability`) where "
    "its scores are trained winner-takes-all (a mixture NLL's weights keep their order); or "
    "model, every row's own mode probabilities",
)  # fmt: skip
RANKING_HEADERS = {
    "expected_error": "the endpoint error expected under each model's own mixture",
    "hit_probability": "the chance of a hit where the scores are winner-takes-all",
    "model": "each model's own probabilities",
}
flags.DEFINE_bool(
    "train_missing", True, "train the lane scorer and any requested model that has no checkpoint"
)
flags.DEFINE_bool(
    "quick", False, "4 scenes, no training (untrained rows skipped): a smoke test of the pipeline"
)
flags.DEFINE_enum(
    "attack_convention", attack.DEFAULT_CONVENTION, list(attack.CONVENTIONS),
    "pseudo ground truth of the attacks: scene_attack reproduces scene-attack's code (the "
    "paper's Table II); exact uses the exact f' and re-times every future step",
)  # fmt: skip
flags.DEFINE_string(
    "mix_of",
    "",
    "SOURCE:PATH of a dataset whose scene mix the tables are also reweighted to (read whole, "
    "e.g. av2_sensor:../shared/data/av2/sensor_logs); empty: no reweighting",
)
flags.DEFINE_string("output_dir", "results/scene_attack", "tables, CSV, JSON and figures")
flags.DEFINE_bool("figures", True, "draw the figures")
flags.DEFINE_bool("progress", True, "progress bars")


def _train(name: str) -> None:
    print(
        f"no {name} checkpoint (or no calibration of its newest one) in "
        f"{zoo.run_dir(name, FLAGS.runs, FLAGS.config)}: training it first"
    )
    zoo.train_named_in_subprocess(name, FLAGS.runs, FLAGS.progress, FLAGS.config)


def _plan(names: list[str], learned_sd: bool) -> tuple[list[str], list[str]]:
    """(rows to evaluate now, rows to train and then evaluate one by one), after printing the
    plan and training the lane scorer when a learned SD row needs it (or dropping untrained
    rows with --quick or --notrain_missing)."""
    missing = [
        n for n in names if n in zoo.PREDICTORS and not zoo.trained(n, FLAGS.runs, FLAGS.config)
    ]
    if missing and (FLAGS.quick or not FLAGS.train_missing):
        print(f"skipping untrained rows {', '.join(missing)} (train them or drop --quick)")
        return [n for n in names if n not in missing], []
    scorer = learned_sd and not zoo.trained("lane_scorer", FLAGS.runs, FLAGS.config)
    plan = ["lane_scorer"] * scorer + missing  # the SD predictors validate with its prior
    for name in plan:  # said before any of it starts: each run takes a while on a CPU
        cfg = zoo.train_config(name, FLAGS.config)
        print(
            f"plan: train {name} ({FLAGS.config} budget: {cfg.epochs} epochs, batch "
            f"{cfg.batch_size}; about {zoo.estimated_train_minutes(name, FLAGS.config)} min on 2 "
            "CPU cores)"
        )
    if plan:
        total = sum(zoo.estimated_train_minutes(n, FLAGS.config) for n in plan)
        ready = [n for n in names if n not in missing]
        print(
            f"plan: about {total} min of training; "
            + (f"{', '.join(ready)} evaluated first, " if ready else "")
            + "each trained row evaluated as soon as it is trained, the tables rewritten each time"
        )
    if scorer:
        _train("lane_scorer")
    return [n for n in names if n not in missing], missing


def _write(results, names, seconds, pending, mix, out: Path) -> None:
    """Print and write the tables of the rows evaluated so far (in --models order)."""
    order = [zoo.display_name(n) for n in names]
    results = dataclasses.replace(
        results, variants={n: results.variants[n] for n in order if n in results.variants}
    )
    source, _, _ = FLAGS.data.partition(":")
    generated = sources.SOURCES[source].path_option is not None  # the path is a preset
    where = f"{canonical_data(FLAGS.data)} {FLAGS.split}" if generated else FLAGS.data
    header = (
        f"# Scene attack: {results.num_scenes} scenes of {where}, {seconds:.0f} s of evaluation "
        f"({jax.device_count()} {jax.default_backend()} device(s)); learned rows: "
        f"{FLAGS.config} budget, modes ranked by {RANKING_HEADERS[FLAGS.ranking]}; lane prior: "
        f"{'trained lane scorer' if results.lane_prior else 'none (uniform)'}; attacks: "
        f"{results.convention} convention. "
        f"MR1 '-': the model's modes have no ranking probabilities (CA's six weigh the same)."
    )
    learned = [n for n in names if n in zoo.PREDICTORS] + ["lane_scorer"] * results.lane_prior
    if learned:  # the missing rows train on the embedded default
        header += f" Trained on: {zoo.describe_training_data(learned, FLAGS.runs, FLAGS.config)}."
    if pending:
        header += f" Rows still training: {', '.join(pending)}."
    tables = report.paper_tables(results, FLAGS.table, header)
    tables += "\n\n" + report.category_tables(results, mix, FLAGS.mix_of)
    print(tables)
    report.write_results(results, tables, out)
    print(f"\nwrote {out}/tables.md, results.csv, results.json", flush=True)


def main(argv):
    del argv
    unknown = [n for n in FLAGS.models if n not in zoo.BASELINES + zoo.PREDICTORS]
    if unknown:
        raise app.UsageError(
            f"--models: unknown {unknown}; choose from {zoo.BASELINES + zoo.PREDICTORS}"
        )
    max_scenes = 4 if FLAGS.quick else FLAGS.max_scenes
    data_dir = evaluation_shards(
        FLAGS.data, FLAGS.split, max_scenes, FLAGS.sample_seed, progress=FLAGS.progress
    )
    reader = ShardReader(data_dir)
    scenes = min(len(reader), max_scenes) if max_scenes else len(reader)
    batch_size = min(FLAGS.batch_size, scenes)
    # Only a learned SD row makes the lane scorer worth training; CA-SD, parameter free, uses
    # its prior when one is trained and a uniform one otherwise (the tables say which).
    wants_sd = any(n.endswith("_sd") for n in FLAGS.models)
    learned_sd = any(n.endswith("_sd") and n in zoo.PREDICTORS for n in FLAGS.models)
    ready, later = _plan(FLAGS.models, learned_sd)
    names = [n for n in FLAGS.models if n in ready or n in later]
    prior = zoo.lane_scorer_prior(reader, FLAGS.runs, FLAGS.config) if wants_sd else None
    variants = report.ABLATION_VARIANTS if FLAGS.table != "main" else report.MAIN_VARIANTS[:2]
    mix = None
    if FLAGS.mix_of:
        mix_dir = prepared_shards(FLAGS.mix_of, "all", progress=FLAGS.progress)
        mix = breakdown.mix_of(ShardReader(mix_dir).manifest)
    out = Path(FLAGS.output_dir)
    results, seconds, evaluated = None, 0.0, {}
    groups = ([ready] if ready else []) + [[n] for n in later]
    # Rows evaluated one after another share the searches on the perturbed maps.
    with tempfile.TemporaryDirectory(prefix="sdwrap-search-") as scratch:
        cache = benchmark.SearchCache(scratch) if len(groups) > 1 else None
        for i, group in enumerate(groups):
            if group[0] in later:
                _train(group[0])
            entries = [
                zoo.entry(name, reader, FLAGS.runs, FLAGS.config, ranking=FLAGS.ranking)
                for name in group
            ]
            evaluated.update(zip(group, entries, strict=True))
            began = time.perf_counter()
            part = benchmark.run(
                entries, report.first_batches(reader, scenes, batch_size), variants=variants,
                prior=prior, workers=FLAGS.workers, progress=FLAGS.progress, total=scenes,
                convention=FLAGS.attack_convention, search_cache=cache,
            )  # fmt: skip
            seconds += time.perf_counter() - began
            results = part if results is None else benchmark.merge(results, part)
            pending = [n for g in groups[i + 1 :] for n in g]
            _write(results, names, seconds, pending, mix, out)
    if FLAGS.figures:
        from sdwrap.figures import perturbation_figure, qualitative_figure

        entries = [evaluated[name] for name in names]  # in --models order
        example = reader[0].example
        perturbation_figure(example, out / "fig3_perturbations.png", power=5)
        qualitative_figure(example, entries, prior, out / "qualitative.png", power=5)
        print(f"wrote {out}/fig3_perturbations.png, qualitative.png")


if __name__ == "__main__":
    huge_pages.reexec()
    xla_cpu.configure()
    console.quiet_libraries()
    compile_cache.enable()
    app.run(main)
