"""Train / val / test splits of every source: disjoint by log, stable, by folder where a dataset
has split folders; a training run never validates on what it trained on."""

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from roads import AV2_SAMPLE, SHARED_DATA

from sdwrap.data import sources, splits
from sdwrap.data.shards import ShardReader
from sdwrap.training import data as training_data

SENSOR_LOGS = SHARED_DATA / "av2" / "sensor_logs"
NGSIM = SHARED_DATA / "commonroad_ngsim"


@settings(max_examples=30, deadline=None)
@given(st.lists(st.text("abcdef0123456789-", min_size=1, max_size=12), unique=True, max_size=40))
def test_every_unit_lands_in_exactly_one_split_and_keeps_it_when_others_join(names):
    config = splits.SplitConfig(val_fraction=0.2, test_fraction=0.1)
    units = [f"/data/{n}" for n in names]
    chosen = splits.assign(units, config)
    assert sorted(u for part in chosen.values() for u in part) == sorted(units)
    more = splits.assign([*units, "/elsewhere/new_log"], config)
    by_hash = [
        config.test_fraction
        <= splits.unit_position(n, config.salt)
        < config.test_fraction + config.val_fraction
        for n in names
    ]  # fmt: skip
    # Stable when val holds a unit by its hash; else the rule that val is never empty moved one
    # there, and a newcomer in the val range may take its place.
    if any(by_hash):
        for split, part in chosen.items():
            assert set(part) <= set(more[split])


def test_the_shares_follow_the_fractions_and_val_is_never_empty_with_two_units():
    units = [f"log-{i:05d}" for i in range(4000)]
    chosen = splits.assign(units, splits.SplitConfig(val_fraction=0.1, test_fraction=0.05))
    assert abs(len(chosen["val"]) / 4000 - 0.1) < 0.02
    assert abs(len(chosen["test"]) / 4000 - 0.05) < 0.015
    for pair in (["a", "b"], ["x", "y"], ["log1", "log2"]):
        two = splits.assign(pair)
        assert len(two["train"]) == len(two["val"]) == 1
    with pytest.raises(ValueError, match="val_fraction 0.6 and test_fraction 0.5"):
        splits.SplitConfig(val_fraction=0.6, test_fraction=0.5)


@pytest.mark.parametrize(("source", "path"), [("av2_sensor", SENSOR_LOGS), ("commonroad", NGSIM)])
def test_a_multi_log_real_source_trains_and_validates_on_different_logs(source, path):
    units = sources.list_units(source, str(path))
    assert len(units) >= 2
    read = {}
    for split in ("train", "val"):
        folder, chosen, line = training_data._split_source(
            source, str(path), split, splits.SplitConfig()
        )
        assert folder == str(path) and f"split {split!r} holds {len(chosen)} of" in line
        read[split] = set(chosen)
    assert read["train"] and read["val"] and not read["train"] & read["val"]
    assert read["train"] | read["val"] == set(units)


def test_the_sumo_splits_share_no_scene(tiny_shards):
    train, val = (ShardReader(tiny_shards[s]) for s in ("train", "val"))
    train_ids = {train[i].scenario_id for i in range(len(train))}
    val_ids = {val[i].scenario_id for i in range(len(val))}
    assert train_ids and val_ids and not train_ids & val_ids


def _linked_dataset(root, layout):
    """Links to the Argoverse 2 sample under the given relative folder names."""
    for name in layout:
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).symlink_to(AV2_SAMPLE, target_is_directory=True)
    return root


def test_a_dataset_with_split_folders_is_read_by_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SDWRAP_CACHE", str(tmp_path / "cache"))
    data = _linked_dataset(tmp_path / "av2", ["train/s1", "train/s2", "val/s3"])
    val = training_data.prepared_shards(f"av2:{data}", "val", workers=1, progress=False)
    assert f"split 'val' is the folder {data / 'val'}" in capsys.readouterr().err
    assert len(ShardReader(val)) == 1
    train = training_data.prepared_shards(f"av2:{data}", "train", workers=1, progress=False)
    assert len(ShardReader(train)) == 2 and train != val


def test_a_split_that_would_be_empty_is_an_error_naming_the_fix(tmp_path, monkeypatch):
    monkeypatch.setenv("SDWRAP_CACHE", str(tmp_path / "cache"))
    with pytest.raises(ValueError, match=r"split 'val' is empty .* or --split=all"):
        training_data.prepared_shards(f"av2:{AV2_SAMPLE}", "val", workers=1, progress=False)
    whole = training_data.prepared_shards(f"av2:{AV2_SAMPLE}", "all", workers=1, progress=False)
    assert len(ShardReader(whole)) == 1
