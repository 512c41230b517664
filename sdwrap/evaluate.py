"""Evaluation of predictors on a stream of scenarios: scenes, centrelines, predictions, metrics.

The parameter-free constant-acceleration baselines are evaluated here, on records as the shard
pipeline builds them; learned models plug in through the same `Prediction` type. Batches are
padded to a fixed size so that every jitted call has one shape.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable

import jax
import numpy as np
from tqdm import tqdm

from sdwrap import baselines, metrics
from sdwrap.centrelines import CentrelineConfig
from sdwrap.data.labels import make_record
from sdwrap.scene import Scenario, SceneConfig, stack_scenes

BASELINES = baselines.NAMES


def _baseline_step(model: str) -> Callable:
    if model == "ca":
        return jax.jit(
            jax.vmap(lambda scene, *_: metrics.prediction_metrics(baselines.ca(scene), scene))
        )
    if model == "ca_sd":

        def one(scene, xy, point_mask, mask):
            return metrics.prediction_metrics(
                baselines.constant_acceleration_sd(scene, xy, point_mask, mask), scene
            )

        return jax.jit(jax.vmap(one))
    raise ValueError(f"unknown baseline {model!r}; expected one of {BASELINES}")


def evaluate_baseline(
    model: str,
    scenarios: Iterable[Scenario],
    *,
    scene_config: SceneConfig = SceneConfig(),
    centreline_config: CentrelineConfig = CentrelineConfig(),
    batch_size: int = 32,
    progress: bool = True,
) -> dict[str, float]:
    """Mean metrics of CA ("ca") or CA-SD with all N * 6 modes ("ca_sd") over `scenarios`,
    each made into a record as the shard pipeline makes it (`labels.make_record`).

    Scenarios that cannot be turned into a scene or centrelines are skipped and counted in the
    result's 'skipped' entry, never dropped silently.
    """
    skipped = 0

    def records():
        nonlocal skipped
        for scenario in scenarios:
            try:
                yield make_record(scenario, scene_config, centreline_config)
            except ValueError as error:
                skipped += 1
                tqdm.write(f"skipped {scenario.scenario_id}: {error}")

    summary = evaluate_baseline_records(model, records(), batch_size=batch_size, progress=progress)
    summary["skipped"] = float(skipped)
    return summary


def evaluate_baseline_records(
    model: str, records: Iterable, *, batch_size: int = 32, progress: bool = True
) -> dict[str, float]:
    """`evaluate_baseline` over records (`sdwrap.data.shards.Record`) whose scenes and
    centrelines are built: a split's cached shards, say (`experiments/train.py --model=ca`)."""
    pairs = ((r.example.scene, r.example.centrelines) for r in records)
    summary = _evaluate(model, pairs, batch_size, progress)
    summary["skipped"] = 0.0
    return summary


def _evaluate(model: str, pairs, batch_size: int, progress: bool) -> dict[str, float]:
    """Metrics over (scene, centrelines) pairs, in batches padded to `batch_size`."""
    step = _baseline_step(model)
    rows, fallbacks = [], 0
    bar = tqdm(desc=f"evaluate {model}", unit="scene", disable=not progress)
    stream = iter(pairs)
    for batch in iter(lambda: list(itertools.islice(stream, batch_size)), []):
        count = len(batch)
        padded = batch + [batch[-1]] * (batch_size - count)
        lines = [c for _, c in padded]
        fallbacks += sum(bool(c.is_fallback) for c in lines[:count])
        stacked = stack_scenes([s for s, _ in padded])
        xy = np.stack([c.xy for c in lines])
        point_mask = np.stack([c.point_mask for c in lines])
        mask = np.stack([c.mask for c in lines])
        values = step(stacked, xy, point_mask, mask)
        rows.append({k: np.asarray(v)[:count] for k, v in values.items()})
        bar.update(count)
    bar.close()
    if not rows:
        raise ValueError("no usable scenario to evaluate")
    merged = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    summary = metrics.summarise(merged)
    summary["centreline_fallbacks"] = float(fallbacks)
    return summary
