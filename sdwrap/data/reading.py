"""The reader contract: what a reader returns for one work unit (`ReadResult`: its scenarios and
its skips counted by reason), how skips are counted and carried between processes
(`SkipCounter`), the skip reasons of a unit that fails (`READ_ERROR`, `UNEXPECTED_ERROR`,
described by `describe_error`) and `SourceNotAvailable`. The registry that calls the readers:
`sdwrap.data.sources`.
"""

from __future__ import annotations

import collections
import dataclasses
import traceback
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from absl import logging

from sdwrap.scene import Scenario

READ_ERROR = "read error"
"""Skip reason of a unit whose reader raised `ValueError`."""
UNEXPECTED_ERROR = "unexpected error"
"""Skip reason of a unit whose reader (or scene building) raised anything else: the message has
the exception type and the line that raised it, as it may be a bug of sdwrap."""

_EXAMPLES_PER_REASON = 5


class SourceNotAvailable(RuntimeError):
    """The reader of a registered source is not there (yet), or its dependency is missing."""


@dataclasses.dataclass
class ReadResult:
    """What a reader makes of one work unit, the one shape every reader returns.

    scenarios: the scenarios read, in order: a list, or an iterator that streams them (those
      yielded before an error of the unit are kept).
    skipped: how many candidates (windows, TVs) of the unit the reader could not use, by
      reason; a reader may list every reason it has, with 0 where none was skipped.
    A unit that cannot be read at all raises `ValueError` instead, its `reason` attribute (if
    any) the skip reason.
    """

    scenarios: Iterable[Scenario]
    skipped: Mapping[str, int] = dataclasses.field(default_factory=dict)

    @property
    def num_skipped(self) -> int:
        return sum(self.skipped.values())


class SkipCounter:
    """Counts skipped scenarios by reason and keeps the first few messages of each reason.

    `add` logs every skip with a message (absl logging, warning level). Counters from worker
    processes are combined with `merge`; `to_json` / `from_json` carry them through JSON
    manifests.
    """

    def __init__(self) -> None:
        self.counts: collections.Counter[str] = collections.Counter()
        self.examples: dict[str, list[str]] = {}

    def add(
        self, reason: str, where: str, message: str = "", *, count: int = 1, log: bool = True
    ) -> None:
        """Count `count` skips of one reason.

        reason: short key (e.g. 'read error'); where: scenario id or path; message: the error.
        A skip with a message (an error) is logged; one without (a reader's count of candidates
        it could not use: windows too short, SUMO TVs that do not move) is only counted, so a
        source of many units (every SUMO network) does not fill the console.
        """
        if count <= 0:
            return
        self.counts[reason] += count
        text = f"{where}: {message}" if message else where
        if count > 1:
            text = f"{text} ({count} scenarios)"
        examples = self.examples.setdefault(reason, [])
        if len(examples) < _EXAMPLES_PER_REASON:
            examples.append(text)
        if log and message:
            logging.warning("skipped (%s) %s", reason, text)

    def merge(self, other: SkipCounter) -> None:
        for reason, count in other.counts.items():
            self.counts[reason] += count
            examples = self.examples.setdefault(reason, [])
            room = _EXAMPLES_PER_REASON - len(examples)
            examples.extend(other.examples.get(reason, [])[: max(room, 0)])

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def to_json(self) -> dict[str, Any]:
        return {"counts": dict(sorted(self.counts.items())), "examples": self.examples}

    @classmethod
    def from_json(cls, record: Mapping[str, Any]) -> SkipCounter:
        out = cls()
        out.counts.update(record.get("counts", {}))
        out.examples = {k: list(v) for k, v in record.get("examples", {}).items()}
        return out

    def format(self) -> str:
        """One line: 'N (reason a, reason b)' or '0'."""
        if not self.total:
            return "0"
        parts = ", ".join(f"{reason} {count}" for reason, count in sorted(self.counts.items()))
        return f"{self.total} ({parts})"

    def __repr__(self) -> str:
        return f"SkipCounter({self.format()})"


def describe_error(error: BaseException) -> str:
    """'Type: message (at file.py:line in function)', the innermost frame of the traceback."""
    text = f"{type(error).__name__}: {error}"
    frames = traceback.extract_tb(error.__traceback__)
    if frames:
        last = frames[-1]
        text += f" (at {Path(last.filename).name}:{last.lineno} in {last.name})"
    return text
