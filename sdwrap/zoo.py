"""Named models for the entry points: how each is trained by default, where its run lives, and
how the benchmark gets a predictor from its checkpoint.

Runs live in `<runs>/<name>/` (default `runs/` under the working directory): Orbax checkpoints,
metrics.csv and run.json, as written by `sdwrap.training.train`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from sdwrap.benchmark import Entry, Prior
from sdwrap.data.shards import ShardReader
from sdwrap.models.constant_acceleration import constant_acceleration
from sdwrap.training import TrainConfig, restore_params
from sdwrap.training.tasks import lane_scorer_task

DEFAULT_RUNS = Path("runs")
BASELINES = ("ca", "ca_sd")
LEARNED = ("lane_scorer",)

# The paper's appendix: ten epochs at lr 1e-4, batch 128.
TRAIN_CONFIGS = {
    "lane_scorer": TrainConfig(epochs=10, batch_size=128, learning_rate=1e-4, checkpoint_every=200),
}
DISPLAY = {"ca": "CA", "ca_sd": "CA-SD", "lane_scorer": "lane scorer"}


def run_dir(name: str, runs: str | Path = DEFAULT_RUNS) -> Path:
    return Path(runs) / name


def train_config(name: str, **overrides) -> TrainConfig:
    if name not in TRAIN_CONFIGS:
        raise ValueError(f"no training for {name!r}; trainable: {', '.join(TRAIN_CONFIGS)}")
    return dataclasses.replace(TRAIN_CONFIGS[name], **overrides)


def task(name: str):
    if name == "lane_scorer":
        return lane_scorer_task()[0]
    raise ValueError(f"unknown model {name!r}")


def lane_scorer_prior(reader: ShardReader, runs: str | Path = DEFAULT_RUNS) -> Prior | None:
    """p(C) from the lane scorer's newest good checkpoint; None if it has not been trained."""
    workdir = run_dir("lane_scorer", runs)
    if not (workdir / "checkpoints").exists():
        return None
    task_, model = lane_scorer_task()
    params = restore_params(task_, reader, workdir, train_config("lane_scorer"))
    if params is None:
        return None
    return lambda scene, lines: model.prior(params, scene, lines)


def entry(name: str, reader: ShardReader, runs: str | Path = DEFAULT_RUNS) -> Entry:
    """The benchmark `Entry` of a named model (learned ones from their checkpoints)."""
    del reader, runs
    if name == "ca":
        return Entry(DISPLAY[name], lambda scene, graph: constant_acceleration(scene), False)
    if name == "ca_sd":
        return Entry(DISPLAY[name], lambda scene, graph: constant_acceleration(scene), True)
    raise ValueError(f"unknown benchmark model {name!r}; available: {', '.join(BASELINES)}")
