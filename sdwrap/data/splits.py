"""Train / val / test splits of any source, so that a run never validates on what it trained on.

A dataset laid out as Argoverse 2 ships it, `DIR/train/`, `DIR/val/`, `DIR/test/`, is read by
folder. Anything else is split by a hash of each unit's name: a unit is what a reader reads as
one (an Argoverse 2 scenario folder, a sensor-log folder, a CommonRoad recording, an Argoverse 1
CSV), so the windows of one log never straddle two splits, and a unit keeps its split when
others are added or removed. The SUMO dataset generates its splits itself (by seed). `all` reads
a source whole: for transfer, where a model trained elsewhere is only evaluated.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Sequence
from pathlib import Path

SPLITS = ("train", "val", "test")
WHOLE = "all"


@dataclasses.dataclass(frozen=True)
class SplitConfig:
    """val_fraction, test_fraction: the expected shares of units in val and test (the rest is
    train); salt: changes every assignment at once (a new draw of the split)."""

    val_fraction: float = 0.1
    test_fraction: float = 0.0
    salt: str = "sdwrap-split-1"

    def __post_init__(self):
        shares = (self.val_fraction, self.test_fraction)
        if not all(0.0 <= s < 1.0 for s in shares) or sum(shares) >= 1.0:
            raise ValueError(
                f"val_fraction {self.val_fraction} and test_fraction {self.test_fraction}: "
                "expected each in [0, 1) and a sum below 1, so that train keeps some units"
            )


def unit_position(name: str, salt: str) -> float:
    """Where a unit falls in [0, 1): test below test_fraction, val up to the two together."""
    digest = hashlib.sha256(f"{salt}\0{name}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2.0**64


def split_folder(path: str | Path, split: str) -> Path | None:
    """`path/split` when `path` has the train/ val/ test/ layout (a train/ and this split's
    folder); None otherwise."""
    folder = Path(path)
    if split in SPLITS and (folder / "train").is_dir() and (folder / split).is_dir():
        return folder / split
    return None


def assign(units: Sequence[str], config: SplitConfig = SplitConfig()) -> dict[str, list[str]]:
    """{split: its units, in the given order}, by a hash of each unit's file or folder name.

    With two units or more and a nonzero val_fraction, val is never left empty: the unit nearest
    the val range moves there (a small dataset would otherwise validate on nothing)."""
    # By name, not path: the same log under two folders (a copy) stays in one split.
    position = {u: unit_position(Path(u).name, config.salt) for u in units}

    def split_of(unit: str) -> str:
        p = position[unit]
        if p < config.test_fraction:
            return "test"
        return "val" if p < config.test_fraction + config.val_fraction else "train"

    chosen = {u: split_of(u) for u in units}
    trains = [u for u in units if chosen[u] == "train"]
    if config.val_fraction and len(trains) >= 2 and "val" not in chosen.values():
        chosen[min(trains, key=position.get)] = "val"
    return {s: [u for u in units if chosen[u] == s] for s in SPLITS}


__all__ = ["SPLITS", "WHOLE", "SplitConfig", "assign", "split_folder", "unit_position"]
