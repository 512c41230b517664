"""Validation metrics against training samples seen, from the runs' own logs.

    python benchmarks/learning_curves.py [--models=mpp,lanegcn] [--runs=runs]
        [--metrics=min_ade_m,orp_pct,mr1_pct]

Reads `<runs>/<model>/metrics.csv` (written by the training loop: validation after every epoch,
and every `--eval_every` steps with `python experiments/train.py --eval_every=N`) and prints,
per model, one row per validation: step, epoch, samples seen (step x batch size from run.json
or the training config) and the chosen metrics, then the change over the last quarter of the
samples seen, so it shows whether a curve still falls where the budget ends. A history-dropout
row (`*_do`, the TV's history dropped in `tasks.HISTORY_DROPOUT` of its training samples) is
also set beside its full-history twin at equal samples that carried the TV's history, when
both runs are there. A longer curve:
`python experiments/train.py --model=mpp --epochs=16 --eval_every=250 --workdir=runs/mpp_x4`.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

from absl import app, flags

from sdwrap import benchmark, console, zoo
from sdwrap.training import tasks

FLAGS = flags.FLAGS
flags.DEFINE_list("models", ["mpp", "lanegcn"], "run names under --runs")
flags.DEFINE_string("runs", str(zoo.DEFAULT_RUNS), "where trained runs live")
flags.DEFINE_list("metrics", ["min_ade_m", "orp_pct", "mr1_pct"], "validation metrics")


def validation_rows(path: Path) -> list[tuple[int, int, dict[str, float]]]:
    """(step, epoch, {metric: value}) of every validation in a run's metrics.csv, by step."""
    by_step: dict[int, tuple[int, dict[str, float]]] = {}
    with path.open(newline="") as f:
        for line, row in enumerate(csv.DictReader(f), start=2):
            if row.get("split") != "val":
                continue
            try:
                step, epoch, value = int(row["step"]), int(row["epoch"]), float(row["value"])
            except (KeyError, TypeError, ValueError):
                raise ValueError(f"{path}:{line}: malformed row {row}") from None
            by_step.setdefault(step, (epoch, {}))[1][row["metric"]] = value
    return [(s, e, m) for s, (e, m) in sorted(by_step.items())]


def _batch_size(workdir: Path, name: str) -> int:
    run = workdir / "run.json"
    if run.exists():
        size = json.loads(run.read_text()).get("config", {}).get("batch_size")
        if size:
            return int(size)
    return zoo.train_config(name).batch_size


def against_full_history(name: str, rows, twin: str, twin_rows, size: int, metrics) -> str:
    """The dropout run's validations beside its twin's where the twin had seen as many samples
    as the dropout run had seen with the TV's history (the twin's validation nearest below)."""
    share = 1.0 - tasks.HISTORY_DROPOUT
    body = []
    for step, epoch, m in rows:
        with_history = step * size * share
        earlier = [r for r in twin_rows if r[0] * size <= with_history]
        if not earlier:
            continue
        _, t_epoch, t = earlier[-1]
        body.append(
            [str(epoch + 1), f"{with_history:,.0f}", str(t_epoch + 1)]
            + [f"{m[k]:.3f} / {t[k]:.3f}" if k in m and k in t else "-" for k in metrics]
        )
    header = ["epoch", "samples with the TV history", f"{twin} epoch"]
    header += [f"{k} ({name} / {twin})" for k in metrics]
    return (
        f"## {name} against {twin} at equal samples with the TV history\n\n"
        + benchmark.markdown(header, body)
    )


def main(argv):
    del argv
    parts, curves = [], {}
    for name in FLAGS.models:
        workdir = zoo.run_dir(name, FLAGS.runs)
        path = workdir / "metrics.csv"
        if not path.exists():
            parts.append(f"## {name}: no {path}; train it first")
            continue
        rows = validation_rows(path)
        if not rows:
            parts.append(f"## {name}: no validation rows in {path}")
            continue
        size = _batch_size(workdir, name)
        curves[name] = (rows, size)
        body = [
            [str(step), str(epoch + 1), f"{step * size:,}",
             *(f"{m[k]:.3f}" if k in m else "-" for k in FLAGS.metrics)]
            for step, epoch, m in rows
        ]  # fmt: skip
        last = rows[-1]
        quarter = [r for r in rows if r[0] >= 0.75 * last[0] and r is not last]
        trend = "one validation in the last quarter: no trend"
        if quarter:
            first = quarter[0]
            changes = ", ".join(
                f"{k} {last[2][k] - first[2][k]:+.3f}"
                for k in FLAGS.metrics
                if k in last[2] and k in first[2]
            )
            span = f"{first[0] * size:,} -> {last[0] * size:,} samples"
            trend = f"change over the last quarter ({span}): {changes}"
        header = ["step", "epoch", "samples seen", *FLAGS.metrics]
        parts.append(f"## {name} ({path})\n\n{benchmark.markdown(header, body)}\n\n{trend}")
    for name, (rows, size) in curves.items():
        twin = name.removesuffix("_do")
        if zoo.parse_model_name(name)[2] == "dropout" and twin in curves:
            table = against_full_history(name, rows, twin, curves[twin][0], size, FLAGS.metrics)
            parts.append(table)
    print("\n\n".join(parts))


if __name__ == "__main__":
    console.quiet_libraries()
    app.run(main)
