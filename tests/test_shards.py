"""Scene shards (`sdwrap.data.shards`) and the source registry (`sdwrap.data.sources`).

Records are built from the real AV2 sample and from hand-built one-agent scenarios (straight
road, left and right turns, a lane change, a standing TV); shards are written, read back
identical, streamed in seeded batches, damaged on purpose and interrupted.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from roads import (
    AV2_SAMPLE,
    NUM_FUTURE,
    SPEED_MPS,
    along,
    arc,
    graph,
    lane_area,
    line,
    scenario,
    straight_history,
    then_straight,
)

from sdwrap.data import pipeline, shards, source_registry, sources
from sdwrap.data.av2 import load_scenario
from sdwrap.scene import Lane, SceneConfig

needs_av2 = pytest.mark.skipif(not AV2_SAMPLE.exists(), reason="AV2 sample not available")

SMALL = SceneConfig(max_agents=8, max_lanes=64, max_drivable_edges=1024)
FUTURE_ARCS_M = SPEED_MPS * 0.1 * np.arange(1, NUM_FUTURE + 1)
REPO = Path(__file__).resolve().parents[1]


def straight_road():
    lanes = graph(a=(line((-40, 0), (150, 0)), ()))
    return scenario(lanes, drivable=lane_area(lanes))


def turn(sign: float):
    """A TV turning 90 deg (sign 1: left) on a 15 m radius bend just ahead."""
    approach = line((-40, 0), (0, 0))
    bend = arc((0, 0), 0.0, 15.0, sign * math.pi / 2)
    exit_lane = then_straight(bend, 60.0)
    lanes = graph(a=(approach, ("b",)), b=(bend, ("c",)), c=(exit_lane, ()))
    path = np.concatenate([bend, exit_lane[1:]])
    return scenario(lanes, future_xy=along(path, FUTURE_ARCS_M), drivable=lane_area(lanes))


def lane_change():
    """Two parallel lanes 3.5 m apart; the TV moves from the right one to the left one."""
    right, left = line((-40, 0), (150, 0)), line((-40, 3.5), (150, 3.5))
    lanes = {
        "r": Lane("r", right, left_neighbour="l"),
        "l": Lane("l", left, right_neighbour="r"),
    }
    y = 3.5 * (1 - np.cos(np.pi * np.clip(FUTURE_ARCS_M / 25.0, 0, 1))) / 2
    future = np.stack([FUTURE_ARCS_M, y], -1)
    return scenario(lanes, future_xy=future, drivable=lane_area(lanes))


def standing():
    lanes = graph(a=(line((-40, 0), (150, 0)), ()))
    return scenario(
        lanes, history_xy=straight_history(), future_xy=np.zeros((NUM_FUTURE, 2)) + [0.05, 0.0]
    )


HAND_BUILT = {
    "straight": straight_road,
    "left_turn": lambda: turn(1.0),
    "right_turn": lambda: turn(-1.0),
    "lane_change": lane_change,
    "stationary": standing,
}


def hand_built_records(config: SceneConfig = SMALL, copies: int = 1) -> list[shards.Record]:
    records = []
    for k in range(copies):
        for name, make in HAND_BUILT.items():
            sc = make()
            sc.scenario_id = f"{name}-{k}"
            records.append(shards.make_record(sc, config))
    return records


def av2_record(config: SceneConfig = SceneConfig()) -> shards.Record:
    return shards.make_record(load_scenario(AV2_SAMPLE), config)


def assert_records_equal(a: shards.Record, b: shards.Record) -> None:
    assert a.scenario_id == b.scenario_id and a.source == b.source
    leaves_a = jax.tree_util.tree_leaves_with_path(a.example)
    leaves_b = jax.tree_util.tree_leaves(b.example)
    assert len(leaves_a) == len(leaves_b)
    for (path, x), y in zip(leaves_a, leaves_b, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape, jax.tree_util.keystr(path)
        np.testing.assert_array_equal(x, y, err_msg=jax.tree_util.keystr(path))


# ----------------------------------------------------------------------------------------------
# Scene mix.


@pytest.mark.parametrize("name", list(HAND_BUILT))
def test_scene_mix_of_hand_built_futures(name):
    record = shards.make_record(HAND_BUILT[name](), SMALL)
    assert shards.CATEGORIES[int(record.example.category)] == name


def test_a_standing_tv_with_tracking_noise_is_stationary_and_a_creeping_one_is_not():
    """0.1 m of white noise per axis and step adds up to a path of about 5 m over 30 steps:
    the rule is where the future stays, not how long its path is."""
    rng = np.random.default_rng(0)
    noisy = standing()
    noisy.tracks_xy[0, noisy.num_history :] += rng.normal(0.0, 0.1, (NUM_FUTURE, 2))
    path_m = np.sum(
        np.linalg.norm(np.diff(noisy.tracks_xy[0, noisy.num_history - 1 :], axis=0), axis=1)
    )
    assert path_m > 3.0
    assert shards.CATEGORIES[int(shards.make_record(noisy, SMALL).example.category)] == "stationary"
    creeping = standing()
    creeping.tracks_xy[0, creeping.num_history :, 0] = np.linspace(0.1, 3.0, NUM_FUTURE)
    record = shards.make_record(creeping, SMALL)
    assert shards.CATEGORIES[int(record.example.category)] == "straight"


def test_scene_mix_of_a_curve_and_of_a_missing_future():
    bend = arc((0, 0), 0.0, 80.0, math.radians(22))  # 22 deg over ~31 m
    approach = line((-40, 0), (0, 0))
    lanes = graph(a=(approach, ("b",)), b=(bend, ("c",)), c=(then_straight(bend, 60.0), ()))
    path = np.concatenate([bend, then_straight(bend, 60.0)[1:]])
    curve = scenario(lanes, future_xy=along(path, FUTURE_ARCS_M))
    assert shards.CATEGORIES[int(shards.make_record(curve, SMALL).example.category)] == "curve"
    unknown = straight_road()
    unknown.tracks_valid[:, unknown.num_history :] = False
    record = shards.make_record(unknown, SMALL)
    assert shards.CATEGORIES[int(record.example.category)] == "unknown"
    assert not record.example.tv_future_on_road.any()


def test_on_road_flags_follow_the_exact_polygon():
    sc = straight_road()  # the lane buffered by 1.75 m
    sc.tracks_xy[0, sc.num_history + 20 :, 1] = 5.0  # the last 10 waypoints leave the road
    record = shards.make_record(sc, SMALL)
    assert record.example.tv_future_on_road.tolist() == [True] * 20 + [False] * 10


# ----------------------------------------------------------------------------------------------
# Round trip, batches, integrity.


@needs_av2
def test_round_trip_av2_and_hand_built(tmp_path):
    records = hand_built_records(SMALL)
    manifest = shards.write_shards(
        records, tmp_path / "hand", scene_config=SMALL, records_per_shard=2
    )
    assert [s["num_records"] for s in manifest["shards"]] == [2, 2, 1]
    reader = shards.ShardReader(tmp_path / "hand", scene_config=SMALL, verify_checksums=True)
    assert len(reader) == len(records)
    for k in [4, 0, 3, 1, 2]:  # random access across shards
        assert_records_equal(reader[k], records[k])
    for got, want in zip(reader, records, strict=True):
        assert_records_equal(got, want)

    real = av2_record()
    shards.write_shards([real], tmp_path / "av2")
    (back,) = list(shards.ShardReader(tmp_path / "av2", scene_config=SceneConfig()))
    assert_records_equal(back, real)
    assert back.scenario_id == AV2_SAMPLE.name and back.source == "av2"
    with pytest.raises(shards.ShardError, match="different scene_config.*max_agents=8"):
        shards.ShardReader(tmp_path / "hand", scene_config=SceneConfig())


def test_manifest_records_config_hash_and_spec(tmp_path):
    manifest = shards.write_shards(hand_built_records(SMALL), tmp_path, scene_config=SMALL)
    on_disk = json.loads((tmp_path / shards.MANIFEST_NAME).read_text())
    assert on_disk == manifest
    assert manifest["config_hash"] == shards.config_hash(SMALL)
    assert manifest["config_hash"] != shards.config_hash(SceneConfig())
    assert manifest["config"]["scene_config"]["max_agents"] == 8
    assert manifest["spec"]["scene.agent_xy"] == [[8, 20, 2], "float32"]
    assert manifest["spec"]["centrelines.xy"] == [[8, 200, 2], "float32"]
    assert manifest["summary"]["mix"]["left_turn"] == 1
    assert manifest["summary"]["tv_future_on_road"][1] == 5 * NUM_FUTURE


def ids_of(stream) -> list[list[str]]:
    return [batch.scenario_id.tolist() for batch in stream]


def test_batches_are_fixed_size_and_deterministic_from_the_seed(tmp_path):
    records = hand_built_records(SMALL, copies=2)  # 10 records
    shards.write_shards(records, tmp_path, scene_config=SMALL, records_per_shard=3)
    first = ids_of(shards.batches(tmp_path, 4, seed=7, num_epochs=2))
    assert first == ids_of(shards.batches(tmp_path, 4, seed=7, num_epochs=2))
    assert first != ids_of(shards.batches(tmp_path, 4, seed=8, num_epochs=2))
    assert [len(b) for b in first] == [4] * 5  # 20 records, drop_remainder
    flat = sum(first, [])
    every = sorted(r.scenario_id for r in records)
    assert sorted(flat[:10]) == every and sorted(flat[10:]) == every  # an epoch is a permutation
    assert flat[:10] != flat[10:]  # reshuffled per epoch
    assert ids_of(shards.batches(tmp_path, 4, shuffle=False))[0] == [
        r.scenario_id for r in records[:4]
    ]

    batch = next(iter(shards.batches(tmp_path, 4, seed=7)))
    assert batch.example.scene.agent_xy.shape == (4, 8, 20, 2)
    assert batch.example.centrelines.xy.shape == (4, 8, 200, 2)
    assert batch.example.mask.tolist() == [True] * 4
    by_id = {r.scenario_id: r for r in records}
    for b, sid in enumerate(batch.scenario_id):
        one = jax.tree_util.tree_map(lambda x, b=b: x[b], batch.example)
        assert_records_equal(
            shards.Record(one, str(sid)), dataclasses.replace(by_id[sid], source="")
        )

    padded = list(shards.batches(tmp_path, 4, seed=7, pad_remainder=True))
    assert len(padded) == 3 and padded[-1].example.mask.tolist() == [True, True, False, False]
    assert padded[-1].scenario_id.tolist()[2:] == ["", ""]
    assert sorted(i for b in padded for i in b.scenario_id if i) == every


def test_batch_iterator_state_resumes(tmp_path):
    shards.write_shards(hand_built_records(SMALL, copies=2), tmp_path, scene_config=SMALL)
    stream = shards.batches(tmp_path, 2, seed=1, num_epochs=None)
    iterator = iter(stream)
    next(iterator)
    state = iterator.get_state()
    expected = [next(iterator).scenario_id.tolist() for _ in range(3)]
    resumed = iter(stream)
    resumed.set_state(state)
    assert [next(resumed).scenario_id.tolist() for _ in range(3)] == expected


def test_a_truncated_shard_is_named(tmp_path):
    shards.write_shards(
        hand_built_records(SMALL), tmp_path, scene_config=SMALL, records_per_shard=2
    )
    shard = tmp_path / "scenes-00001.array_record"
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2])
    with pytest.raises(shards.ShardError, match=rf"{shard}: truncated"):
        shards.ShardReader(tmp_path)
    shard.unlink()
    with pytest.raises(
        shards.ShardError, match=rf"{shard}: shard listed in the manifest is missing"
    ):
        shards.ShardReader(tmp_path)


def test_corrupt_bytes_are_named(tmp_path):
    shards.write_shards(
        hand_built_records(SMALL), tmp_path, scene_config=SMALL, records_per_shard=5
    )
    shard = tmp_path / "scenes-00000.array_record"
    data = bytearray(shard.read_bytes())
    data[100:110] = bytes(b ^ 0xFF for b in data[100:110])
    shard.write_bytes(bytes(data))
    shards.ShardReader(tmp_path)  # same size: only the checksums can tell
    with pytest.raises(shards.ShardError, match=rf"{shard}: corrupt shard"):
        shards.ShardReader(tmp_path, verify_checksums=True)
    encoded = bytearray(shards.encode_record(hand_built_records(SMALL)[0]))
    encoded[-50] ^= 0xFF
    with pytest.raises(shards.ShardError, match="x.array_record record 3: corrupt record"):
        shards.decode_record(bytes(encoded), "x.array_record record 3")
    (tmp_path / shards.MANIFEST_NAME).write_text("{not json")
    with pytest.raises(shards.ShardError, match="unreadable manifest"):
        shards.ShardReader(tmp_path)


def test_an_interrupted_write_leaves_no_dataset(tmp_path):
    records = hand_built_records(SMALL)

    def failing():
        yield from records[:3]
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError, match="interrupted"):
        shards.write_shards(failing(), tmp_path, scene_config=SMALL, records_per_shard=2)
    assert sorted(os.listdir(tmp_path)) == []  # no manifest, no shard, no temporary file
    with pytest.raises(shards.ShardError, match="no manifest"):
        shards.ShardReader(tmp_path)
    with pytest.raises(shards.ShardError, match="no manifest"):
        shards.batches(tmp_path, 2)


KILLED_WRITER = """
import sys, time
sys.path.insert(0, {tests!r})
import test_shards
from sdwrap.data import shards
records = test_shards.hand_built_records(test_shards.SMALL)
def slow():
    for k in range(1000):
        yield records[k % len(records)]
        time.sleep(0.05)
shards.write_shards(slow(), {out!r}, scene_config=test_shards.SMALL, records_per_shard=4)
"""


def test_a_killed_write_leaves_no_valid_looking_dataset(tmp_path):
    out = tmp_path / "out"
    code = KILLED_WRITER.format(tests=str(Path(__file__).parent), out=str(out))
    process = subprocess.Popen([sys.executable, "-c", code], cwd=REPO)
    try:
        deadline = time.time() + 60
        while not list(out.glob("scenes-00001.array_record")) and time.time() < deadline:
            time.sleep(0.1)
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()
    assert (out / "scenes-00000.array_record").exists(), "the writer never finished a shard"
    assert not (out / shards.MANIFEST_NAME).exists()
    with pytest.raises(shards.ShardError, match="no manifest"):
        shards.ShardReader(out)
    from array_record.python.array_record_module import ArrayRecordReader

    for shard in out.glob("scenes-*.array_record"):  # every file under a shard name is whole
        reader = ArrayRecordReader(str(shard))
        assert reader.ok() and reader.num_records() == 4
        for data in reader.read_all():
            shards.decode_record(data, str(shard))
    assert all(p.name.endswith(".tmp") for p in out.iterdir() if not p.name.startswith("scenes-"))
    # A new run in the same folder starts clean.
    shards.write_shards(hand_built_records(SMALL), out, scene_config=SMALL)
    assert len(shards.ShardReader(out)) == 5
    assert sorted(p.name for p in out.iterdir()) == [
        shards.MANIFEST_NAME,
        "scenes-00000.array_record",
    ]


# ----------------------------------------------------------------------------------------------
# Sources, preprocessing and the command line.


def copy_sample(folder: Path, *, truncate: bool = False) -> Path:
    folder.mkdir(parents=True)
    for path in AV2_SAMPLE.iterdir():
        shutil.copy(path, folder / path.name)
    if truncate:
        (parquet,) = folder.glob("*.parquet")
        parquet.write_bytes(parquet.read_bytes()[:1000])
    return folder


@needs_av2
def test_a_broken_scenario_folder_is_a_counted_skip(tmp_path):
    data = tmp_path / "data"
    copy_sample(data / "a_good")
    broken = copy_sample(data / "b_broken", truncate=True)
    stream = sources.iter_scenarios("av2", str(data))
    assert [s.scenario_id for s in stream] == [AV2_SAMPLE.name]
    assert dict(stream.skips.counts) == {sources.READ_ERROR: 1}
    assert str(broken) in stream.skips.examples[sources.READ_ERROR][0]
    assert "not a readable parquet" in stream.skips.examples[sources.READ_ERROR][0]

    manifest = shards.preprocess("av2", str(data), tmp_path / "out", workers=1, progress=False)
    summary = manifest["summary"]
    assert summary["written"] == 1 and summary["scenarios_read"] == 2 and summary["units"] == 2
    assert summary["skipped"]["counts"] == {sources.READ_ERROR: 1}
    text = shards.format_summary(manifest)
    assert "skipped 1 (read error 1)" in text and "b_broken" in text


def test_sources_that_are_not_there_say_so(tmp_path):
    with pytest.raises(ValueError, match="unknown source 'nope'"):
        sources.iter_scenarios("nope", str(tmp_path))
    with pytest.raises(FileNotFoundError):
        sources.iter_scenarios("av2", str(tmp_path / "missing"))
    with pytest.raises(sources.SourceNotAvailable, match="'x' is not available yet.*not_here"):
        source_registry._reader("x", "not_here", "load")
    with pytest.raises(sources.SourceNotAvailable, match="av2 has no function load_log"):
        source_registry._reader("x", "av2", "load_log")
    with pytest.raises(FileNotFoundError, match="map_dir"):
        sources.iter_scenarios("av1", str(tmp_path))
    assert sources.parse_option("num_history=20") == ("num_history", 20)
    assert sources.parse_option("split=val") == ("split", "val")


def test_the_av1_and_commonroad_sources_read_their_files():
    fixture = Path(__file__).parent / "fixtures" / "av1"
    if not (fixture / "forecasting").exists():
        pytest.skip("no av1 fixture")
    stream = sources.iter_scenarios("av1", str(fixture), num_history=20)
    (sc,) = list(stream)
    assert sc.source == "av1" and stream.skips.total == 0
    xml = sorted((AV2_SAMPLE.parents[2] / "commonroad_ngsim").glob("*.xml"))
    if xml:
        stream = sources.iter_scenarios("commonroad", str(xml[0]), max_scenarios=2)
        assert len(list(stream)) <= 2 and stream.units == [str(xml[0])]


def test_skip_counter_merges_and_round_trips():
    a, b = sources.SkipCounter(), sources.SkipCounter()
    a.add("read error", "x", "bad", log=False)
    b.add("tv_not_moving", "log", count=3, log=False)
    a.merge(b)
    assert a.total == 4 and a.format() == "4 (read error 1, tv_not_moving 3)"
    back = sources.SkipCounter.from_json(json.loads(json.dumps(a.to_json())))
    assert back.counts == a.counts and back.examples == a.examples


@needs_av2
def test_preprocess_refuses_to_overwrite_and_limits_scenarios(tmp_path):
    data = tmp_path / "data"
    for name in ("a", "b", "c"):
        copy_sample(data / name)
    manifest = shards.preprocess(
        "av2", str(data), tmp_path / "out", workers=1, max_scenarios=2, progress=False
    )
    assert manifest["summary"]["written"] == 2 and len(shards.ShardReader(tmp_path / "out")) == 2
    with pytest.raises(FileExistsError):
        shards.preprocess("av2", str(data), tmp_path / "out", workers=1, progress=False)
    again = shards.preprocess(
        "av2", str(data), tmp_path / "out", workers=1, overwrite=True, progress=False
    )
    assert again["summary"]["written"] == 3


def test_a_sample_is_drawn_across_units_and_only_it_is_built(tmp_path, monkeypatch):
    """`sample_seed` with `max_scenarios`: every unit gives an equal share spread over its
    length (first and last window), in a seeded unit order, and only those scenes are built;
    without a seed the first unit fills the budget alone."""
    units = ["u0", "u1", "u2", "u3"]

    def load(path, unit, options):
        del path, options
        return sources.ReadResult(windows(unit))

    def windows(unit):
        for k in range(10):  # ten windows of one log
            sc = straight_road()
            sc.scenario_id = f"{unit}-{k}"
            yield sc

    monkeypatch.setitem(
        sources.SOURCES, "fake", sources.Source("fake", "test", lambda p, o: units, load)
    )
    built = []
    make_record = shards.make_record
    monkeypatch.setattr(  # where the pipeline's workers (here: this process) call it
        pipeline, "make_record", lambda sc, *a: built.append(sc.scenario_id) or make_record(sc, *a)
    )
    manifest = shards.preprocess(
        "fake", "x", tmp_path / "s0", scene_config=SMALL, workers=1, max_scenarios=8,
        sample_seed=0, progress=False,
    )  # fmt: skip
    ids = [r.scenario_id for r in shards.ShardReader(tmp_path / "s0")]
    assert sorted(ids) == sorted(f"{u}-{k}" for u in units for k in (0, 9))
    assert built == ids  # nothing else was built
    assert manifest["summary"]["sample"] == {"seed": 0, "per_unit": 2}
    order = [i.split("-")[0] for i in ids[::2]]
    assert order == [units[i] for i in np.random.default_rng(0).permutation(4)]
    first = shards.preprocess(
        "fake", "x", tmp_path / "first", scene_config=SMALL, workers=1, max_scenarios=8,
        progress=False,
    )  # fmt: skip
    assert [r.scenario_id for r in shards.ShardReader(tmp_path / "first")] == [
        f"u0-{k}" for k in range(8)
    ]
    assert first["summary"]["sample"] is None
    assert shards.spread_indices(10, 3) == [0, 4, 9] and shards.spread_indices(2, 5) == [0, 1]


@needs_av2
def test_cli_on_the_av2_sample(tmp_path):
    out = tmp_path / "shards"
    result = subprocess.run(
        [sys.executable, "-m", "sdwrap.data", "--source=av2", f"--path={AV2_SAMPLE.parent}",
         f"--output={out}", "--workers=2", "--noprogress"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    text = result.stdout
    assert "scenes written 1 in 1 shard(s)" in text and "skipped 0" in text
    assert "scene mix" in text and "stationary         1  100.0%" in text
    assert "TV ground-truth waypoints on the drivable area (exact): 30 of 30 (100.00%)" in text
    (record,) = list(shards.ShardReader(out, verify_checksums=True))
    assert_records_equal(record, av2_record())  # the workers built what this process builds


def _generated_source(monkeypatch, size: int, broken: str = "") -> list[str]:
    """A source like sumo: splits of `size` scenes from units read in order, each giving the
    five hand-built scenes (labelled); unit `broken` raises. Returns the units it read."""
    read = []

    def load(path, unit, options):
        del path, options
        read.append(unit)
        if unit == broken:
            raise ValueError("network failed (injected)")
        return sources.ReadResult(scenes(unit))

    def scenes(unit):
        for name, make in HAND_BUILT.items():
            sc = make()
            sc.scenario_id, sc.labels = f"{unit}-{name}", {"unit": unit, "k": len(read)}
            yield sc

    fake = sources.Source(
        "fake", "test", lambda path, options: [f"u{k}" for k in range(6)], load,
        split_size=lambda options: size, needs_path=False,
    )  # fmt: skip
    monkeypatch.setitem(sources.SOURCES, "fake", fake)
    return read


def test_a_fixed_size_split_reads_its_units_in_order_until_it_is_full(tmp_path, monkeypatch):
    read = _generated_source(monkeypatch, size=12, broken="u1")
    manifest = shards.preprocess(
        "fake", "", tmp_path, scene_config=SMALL, workers=1, progress=False
    )
    assert manifest["num_records"] == 12 and read == ["u0", "u1", "u2", "u3"]
    assert manifest["summary"]["units"] == 4  # the units read, not the 6 listed
    assert manifest["summary"]["skipped"]["counts"] == {sources.READ_ERROR: 1}
    ids = [r.scenario_id for r in shards.ShardReader(tmp_path)]
    assert ids[:5] == [f"u0-{n}" for n in HAND_BUILT] and ids[5:10] == [
        f"u2-{n}" for n in HAND_BUILT
    ]
    assert ids[10:] == ["u3-straight", "u3-left_turn"]
    # The labels a reader gives its scenarios are in the records (none: an empty mapping).
    assert shards.ShardReader(tmp_path)[5].labels == {"unit": "u2", "k": 3}
    assert hand_built_records()[0].labels == {}
    # A smaller max_scenarios takes the first scenes of the split.
    small = shards.preprocess(
        "fake",
        "",
        tmp_path / "small",
        scene_config=SMALL,
        workers=1,
        progress=False,
        max_scenarios=3,
    )
    assert [r.scenario_id for r in shards.ShardReader(tmp_path / "small")] == ids[:3]
    assert small["num_records"] == 3
    with pytest.raises(ValueError, match="fixed size"):
        shards.preprocess(
            "fake", "", tmp_path / "s", progress=False, max_scenarios=3, sample_seed=0
        )


def test_a_fixed_size_split_its_units_cannot_fill_is_an_error(tmp_path, monkeypatch):
    _generated_source(monkeypatch, size=40, broken="u0")
    with pytest.raises(ValueError, match=r"25 of the split's 40 scenes from all its 6 units"):
        shards.preprocess(
            "fake", "", tmp_path / "out", scene_config=SMALL, workers=1, progress=False
        )
    assert not (tmp_path / "out").exists()


def test_cached_records_are_the_ones_read_and_the_budget_holds(tiny_shards):
    import pickle

    reader = shards.ShardReader(tiny_shards["val"])
    fresh = shards.ShardReader(tiny_shards["val"])
    assert reader.cache_records(reader.record_bytes * 2) == 2  # room for two records
    first = [reader[i] for i in range(len(reader))]
    assert len(reader._cache) == 2
    assert reader[0] is first[0] and reader[1] is first[1]  # served from memory
    for i in range(len(reader)):
        a, b = jax.tree.leaves(first[i].example), jax.tree.leaves(fresh[i].example)
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
        assert first[i].scenario_id == fresh[i].scenario_id
    assert not pickle.loads(pickle.dumps(reader))._cache  # workers start empty
    assert reader.cache_records(0) == 0
