"""Preprocess a dataset into scene shards and print the summary.

    python -m sdwrap.data --source=av2 --path=DIR --output=OUT [--workers=2] [--max_scenarios=N]
        [--option=KEY=VALUE ...] [--records_per_shard=1024] [--overwrite]
        [--runner=beam --beam_options="--runner=DirectRunner --direct_num_workers=2"]

--source picks the reader (`sdwrap.data.sources`: av2, sumo, commonroad, av1, av2_sensor),
--option passes reader options (e.g. --option=split=val for sumo, --option=num_history=20).
The SUMO dataset needs no --path: `python -m sdwrap.data --source=sumo --option=split=val
--output=OUT` simulates the networks of its val split in the workers and writes its
`SumoConfig.size('val')` scenes (--option=num_val=200 and any other `SumoConfig` field change
the config; --path=free_flow starts from the free-flow preset instead of the default, city:
`sdwrap.data.sumo.PRESETS`).
The scene and centreline settings are the defaults of `SceneConfig` and `CentrelineConfig`;
change them in code (`sdwrap.data.shards.preprocess`). Shards, manifest and summary format:
`sdwrap.data.shards`. --runner=beam runs the same preprocessing as an Apache Beam pipeline
(`sdwrap.data.beam_pipeline`, the optional extra: pip install -e '.[beam]'), with Beam's own
flags in --beam_options; its workers are Beam's, so --workers is for the default runner only.
"""

from __future__ import annotations

from absl import app, flags

from sdwrap import console
from sdwrap.data import shards, sources

FLAGS = flags.FLAGS
flags.DEFINE_enum("source", "av2", sources.source_names(), "dataset reader")
flags.DEFINE_string("path", None, "what the reader reads (a directory, file or cache root)")
flags.DEFINE_string("output", None, "shard directory to write")
flags.DEFINE_integer("workers", 2, "worker processes (1: in this process)")
flags.DEFINE_integer("max_scenarios", 0, "stop after this many scenarios (0: all)")
flags.DEFINE_integer("records_per_shard", 1024, "scenes per shard file")
flags.DEFINE_multi_string("option", [], "reader option KEY=VALUE (value parsed as JSON if it can)")
flags.DEFINE_bool("overwrite", False, "replace an existing shard directory")
flags.DEFINE_bool("progress", True, "show a progress bar")
flags.DEFINE_enum(
    "runner", "multiprocessing", ["multiprocessing", "beam"],
    "multiprocessing: --workers processes here; beam: an Apache Beam pipeline",
)  # fmt: skip
flags.DEFINE_string(
    "beam_options", "",
    "Beam pipeline flags for --runner=beam, e.g. '--runner=DirectRunner --direct_num_workers=2 "
    "--direct_running_mode=multi_processing' (default: the DirectRunner in this process)",
)  # fmt: skip
flags.mark_flag_as_required("output")


def main(argv) -> None:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {' '.join(argv[1:])}")
    if FLAGS.path is None and sources.SOURCES[FLAGS.source].needs_path:
        raise app.UsageError(f"--path is required for --source={FLAGS.source}")
    try:
        options = dict(sources.parse_option(o) for o in FLAGS.option)
    except ValueError as error:
        raise app.UsageError(f"--option: {error}") from None
    try:
        manifest = _preprocess(options)
    except (shards.NoSpaceError, FileExistsError) as error:
        raise SystemExit(f"error: {error}") from None
    except shards.ShardError:
        raise
    except ValueError as error:  # nothing usable was read (every unit skipped, with reasons)
        raise SystemExit(f"error: {error}") from None
    except (sources.SourceNotAvailable, FileNotFoundError) as error:
        raise app.UsageError(str(error)) from None
    print(shards.format_summary(manifest, FLAGS.output))


def _preprocess(options: dict) -> dict:
    options = sources.path_options(FLAGS.source, FLAGS.path or "") | options
    common = {
        "options": options,
        "max_scenarios": FLAGS.max_scenarios,
        "records_per_shard": FLAGS.records_per_shard,
        "overwrite": FLAGS.overwrite,
    }
    if FLAGS.runner == "multiprocessing":
        if FLAGS.beam_options:
            raise app.UsageError("--beam_options needs --runner=beam")
        return shards.preprocess(
            FLAGS.source, FLAGS.path or "", FLAGS.output, workers=FLAGS.workers,
            progress=FLAGS.progress, **common,
        )  # fmt: skip
    if FLAGS["workers"].present:
        raise app.UsageError(
            "--workers is for --runner=multiprocessing; give Beam's workers in --beam_options "
            "(e.g. --direct_num_workers=2)"
        )
    try:
        from sdwrap.data import beam_pipeline
    except ImportError as error:  # Beam is not installed: the message names the extra
        raise SystemExit(f"error: {error}") from None
    try:
        return beam_pipeline.preprocess(
            FLAGS.source, FLAGS.path or "", FLAGS.output, beam_options=FLAGS.beam_options,
            **common,
        )  # fmt: skip
    except beam_pipeline.PipelineFailed as error:  # Beam's logs above have the traceback
        raise SystemExit(f"error: {error}") from None


if __name__ == "__main__":
    console.quiet_libraries()
    app.run(main)
