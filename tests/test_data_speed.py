"""benchmarks/data_speed.py on three linked copies of the real Argoverse 2 sample."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest
from roads import AV2_SAMPLE

from sdwrap.data import shards, sources

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def data_speed():
    spec = importlib.util.spec_from_file_location(
        "data_speed", ROOT / "benchmarks" / "data_speed.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_copies_are_separate_units_that_preprocess_like_the_sample(data_speed, tmp_path):
    root = data_speed.linked_copies(AV2_SAMPLE.parent, 3, tmp_path)
    units = sources.list_units("av2", str(root))
    assert len(units) == 3
    manifest = shards.preprocess("av2", str(root), tmp_path / "out", workers=1, progress=False)
    assert manifest["summary"]["written"] == 3
    stages = data_speed.stage_times(root)
    assert set(stages) == {"read", "scene", "centrelines", "label", "encode"}
    assert all(math.isfinite(s) and s >= 0 for s in stages.values())
    assert stages["read"] > 0 and stages["scene"] > 0


def test_a_path_without_scenario_folders_is_a_usage_error(data_speed, tmp_path):
    from absl import app

    with pytest.raises(app.UsageError, match="no scenario folders"):
        data_speed.linked_copies(tmp_path, 2, tmp_path / "into")
