"""What a training run logs: `metrics.csv` and TensorBoard event files, in the run directory.

`metrics.csv` is long-format (step, epoch, split, metric, value), readable by any CSV reader and
by `benchmarks/learning_curves.py`. Every call writes its rows in one write and flushes, so a
kill can tear at most the file's last line; on resume that torn line is dropped with a warning,
while a malformed row anywhere else is an error naming the file and line (it means the file was
edited or belongs to something else). Rows after the step a run resumes from are dropped, since
the resumed run logs them again.

TensorBoard (`tensorboard --logdir runs/`) gets the same scalars as `<split>/<metric>`; a resumed
run opens its writer with `purge_step`, which tells TensorBoard to discard the events a killed
run wrote after that step.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

from tensorboardX import SummaryWriter

FIELDS = ("step", "epoch", "split", "metric", "value")


def _parse(row: list[str]) -> tuple[int, int, str, str, float]:
    step, epoch, split, metric, value = row  # ValueError unless exactly five fields
    return int(step), int(epoch), split, metric, float(value)


def read_rows(path: Path) -> tuple[list[list[str]], bool]:
    """(the data rows of a metrics.csv, whether a torn last line was dropped)."""
    text = path.read_text()
    lines = text.splitlines()
    if not lines or lines[0].split(",") != list(FIELDS):
        raise ValueError(f"{path}:1: not a metrics log (expected the header {','.join(FIELDS)})")
    rows, torn = [], False
    for number, row in enumerate(csv.reader(lines[1:]), start=2):
        try:
            _parse(row)
        except ValueError:
            if number == len(lines) and not text.endswith("\n"):
                torn = True  # the write a kill interrupted
                break
            raise ValueError(
                f"{path}:{number}: malformed row {','.join(row)!r} (expected "
                f"{','.join(FIELDS)}); fix or delete the line"
            ) from None
        rows.append(row)
    return rows, torn


class MetricsLog:
    """metrics.csv plus TensorBoard events; `resume_step` keeps the rows up to that step.
    `writer=False` (the other processes of a multi-process run) writes nothing."""

    def __init__(
        self, path: Path, resume_step: int | None, *, tensorboard: bool = True, writer: bool = True
    ):
        self.path = Path(path)
        self.writer = writer
        self.events = None
        if not writer:
            return
        rows: list[list[str]] = []
        if resume_step is not None and self.path.exists():
            rows, torn = read_rows(self.path)
            if torn:
                print(f"warning: {self.path}: dropped a torn last line (a run killed mid-write)")
            rows = [r for r in rows if int(r[0]) <= resume_step]
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        with tmp.open("w", newline="") as f:
            csv.writer(f).writerows([FIELDS, *rows])
        tmp.replace(self.path)
        if tensorboard:
            purge = resume_step + 1 if resume_step is not None else None
            self.events = SummaryWriter(str(self.path.parent), purge_step=purge)

    def write(self, step: int, epoch: int, split: str, values: dict[str, float]) -> None:
        if not self.writer:
            return
        buffer = io.StringIO()
        writer = csv.writer(buffer)
        for name, value in values.items():
            writer.writerow([step, epoch, split, name, f"{float(value):.6g}"])
        with self.path.open("a", newline="") as f:
            f.write(buffer.getvalue())
            f.flush()
        if self.events is not None:
            for name, value in values.items():
                if math.isfinite(float(value)):
                    self.events.add_scalar(f"{split}/{name}", float(value), step)
            self.events.flush()

    def close(self) -> None:
        if self.events is not None:
            self.events.close()
            self.events = None

    def __enter__(self) -> MetricsLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
