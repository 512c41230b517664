"""Fuzzing the readers through preprocessing: one corrupt unit among good ones never ends the run.

Each case copies real samples (`../shared/data`, never into the repository) or the synthetic
Argoverse 1 fixture into tmp_path as several good units plus one unit edited by a corruption
(truncated or garbage files, NaN / inf / outlier coordinates, duplicated rows, agents at 1e7 m,
links of the wrong type, impossible time steps, an empty or degenerate drivable area), runs
`shards.preprocess` (what `python -m sdwrap.data` calls; one case runs the command line) and
asserts: no exception escapes, the corrupt unit is counted as a skip whose example names it,
every good unit is written, and every written scene is finite where valid with no agent faster
than `sources.MAX_SPEED_MPS`. `test_zz_summary` prints inputs tried / skipped with a reason /
escaped (run with -s to see it).
"""

from __future__ import annotations

import collections
import json
import math
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from roads import AV2_SAMPLE, SHARED_DATA

from sdwrap.data import labels, shards, sources
from sdwrap.scene import SceneConfig

REPO = Path(__file__).resolve().parents[1]
AV1_FIXTURE = Path(__file__).resolve().parent / "fixtures" / "av1"
COMMONROAD = SHARED_DATA / "commonroad_ngsim" / "USA_US101-4_1_T-1.xml"
SENSOR_LOG = SHARED_DATA / "av2" / "sensor_logs" / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
DT_S = 0.1

SUMMARY: collections.Counter[str] = collections.Counter()
CASE_REASONS: dict[str, str] = {}  # case -> its skip reason and message, for the summary
GOOD = ("good_0", "good_1")
BAD = "bad"


# ----------------------------------------------------------------------------------------------
# Building the datasets: good units, one corrupted.


def copy_av2(src: Path, folder: Path) -> Path:
    """A copy of an AV2 scenario folder whose files (and so scenario id) are named `folder`."""
    folder.mkdir(parents=True)
    shutil.copy(next(src.glob("scenario_*.parquet")), folder / f"scenario_{folder.name}.parquet")
    shutil.copy(
        next(src.glob("log_map_archive_*.json")), folder / f"log_map_archive_{folder.name}.json"
    )
    return folder


def av2_files(folder: Path) -> tuple[Path, Path]:
    return next(folder.glob("scenario_*.parquet")), next(folder.glob("log_map_archive_*.json"))


def edit_json(path: Path, change) -> None:
    archive = json.loads(path.read_text())
    change(archive)
    path.write_text(json.dumps(archive))  # NaN / Infinity are written as such


def edit_table(path: Path, change) -> None:
    table = pq.read_table(path)
    columns = {name: table.column(name).to_pylist() for name in table.column_names}
    change(columns)
    pq.write_table(pa.table(columns), path)


def truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def garbage(path: Path) -> None:
    path.write_bytes(np.random.default_rng(0).bytes(4096))


def near_lane(archive) -> dict:
    """The vehicle lane segment with the most centreline points (one the reader keeps)."""
    return max(
        (s for s in archive["lane_segments"].values() if s["lane_type"] == "VEHICLE"),
        key=lambda s: len(s.get("centerline", s["left_lane_boundary"])),
    )


def first_area(archive) -> dict:
    return next(iter(archive["drivable_areas"].values()))


def focal_rows(columns, timestep=None) -> list[int]:
    focal = columns["focal_track_id"][0]
    return [
        i
        for i, (track, t) in enumerate(zip(columns["track_id"], columns["timestep"], strict=True))
        if track == focal and (timestep is None or t == timestep)
    ]


def duplicate_focal_row(columns) -> None:
    """The focal track gets a second row at timestep 49 (4.9 s), 30 m ahead."""
    (row,) = focal_rows(columns, 49)
    for name, values in columns.items():
        values.append(values[row] + 30.0 if name == "position_x" else values[row])


def other_agent_at(columns, x: float) -> None:
    """One row (at timestep 40) of a non-focal vehicle is moved to x."""
    focal = columns["focal_track_id"][0]
    for i, (track, t) in enumerate(zip(columns["track_id"], columns["timestep"], strict=True)):
        if track != focal and t == 40:
            columns["position_x"][i] = x
            return
    raise AssertionError("no other agent at timestep 40")


def lane_field(key, value):
    def change(archive):
        near_lane(archive)[key] = value

    return change


def centreline_vertex(value):
    def change(archive):
        near_lane(archive)["centerline"][1]["x"] = value

    return change


def area_vertex(value):
    def change(archive):
        first_area(archive)["area_boundary"][1]["x"] = value

    return change


def degenerate_areas(archive) -> None:
    for area in archive["drivable_areas"].values():
        point = area["area_boundary"][0]
        area["area_boundary"] = [dict(point), dict(point), dict(point)]


def move_areas(archive) -> None:
    for area in archive["drivable_areas"].values():
        for point in area["area_boundary"]:
            point["x"] += 1e5


def json_case(change):
    return lambda folder: edit_json(av2_files(folder)[1], change)


def table_case(change):
    return lambda folder: edit_table(av2_files(folder)[0], change)


AV2_CASES = {
    "truncated parquet": lambda f: truncate(av2_files(f)[0]),
    "garbage parquet": lambda f: garbage(av2_files(f)[0]),
    "missing parquet": lambda f: av2_files(f)[0].unlink(),
    "truncated map": lambda f: truncate(av2_files(f)[1]),
    "garbage map": lambda f: garbage(av2_files(f)[1]),
    "nan drivable-area vertex": json_case(area_vertex(math.nan)),
    "inf drivable-area vertex": json_case(area_vertex(math.inf)),
    "nan centreline vertex": json_case(centreline_vertex(math.nan)),
    "inf centreline vertex": json_case(centreline_vertex(-math.inf)),
    "outlier centreline vertex 1e9": json_case(centreline_vertex(1e9)),
    "string centreline vertex": json_case(centreline_vertex("east")),
    "successors 5": json_case(lane_field("successors", 5)),
    "predecessors a string": json_case(lane_field("predecessors", "12")),
    "neighbour an object": json_case(lane_field("left_neighbor_id", {"id": 1})),
    "lane segment an int": json_case(
        lambda a: a["lane_segments"].update({next(iter(a["lane_segments"])): 7})
    ),
    "lane_segments a list": json_case(lambda a: a.update(lane_segments=[1, 2])),
    "no drivable area": json_case(lambda a: a.update(drivable_areas={})),
    "degenerate drivable area": json_case(degenerate_areas),
    "drivable area 100 km away": json_case(move_areas),
    "duplicated focal row": table_case(duplicate_focal_row),
    "agent at 1e7": table_case(lambda c: other_agent_at(c, 1e7)),
    "nan focal position": table_case(
        lambda c: c["position_x"].__setitem__(focal_rows(c, 30)[0], math.nan)
    ),
    "focal track_id changes": table_case(
        lambda c: c["focal_track_id"].__setitem__(0, "someone else")
    ),
}


def commonroad_copy(folder: Path, name: str) -> Path:
    """A copy of the US101 file with benchmarkID `name` (so its scenario ids are its own)."""
    text = COMMONROAD.read_text().replace(
        'benchmarkID="USA_US101-4_1_T-1"', f'benchmarkID="{name}"', 1
    )
    path = folder / f"{name}.xml"
    path.write_text(text)
    return path


def xml_sub(pattern: str, replacement: str, count: int = 1):
    def change(path: Path) -> None:
        text, n = re.subn(pattern, replacement, path.read_text(), count=count)
        assert n, pattern
        path.write_text(text)

    return change


def move_states(path: Path, step: int, x: float) -> None:
    """Every obstacle state at time step `step` moved to x."""
    tree = ET.parse(path)
    moved = 0
    for state in tree.getroot().iter("state"):
        if state.findtext("time/exact") == str(step):
            state.find("position/point/x").text = repr(x)
            moved += 1
    assert moved
    tree.write(path)


COMMONROAD_CASES = {
    "truncated xml": truncate,
    "garbage xml": garbage,
    "timeStepSize inf": xml_sub(r'timeStepSize="0.1"', 'timeStepSize="inf"'),
    "timeStepSize nan": xml_sub(r'timeStepSize="0.1"', 'timeStepSize="nan"'),
    "timeStepSize 1e300": xml_sub(r'timeStepSize="0.1"', 'timeStepSize="1e300"'),
    "huge time/exact": xml_sub(
        r"(?s)(<trajectory>\s*<state>\s*<position>.*?</position>.*?<time>\s*<exact>)\d+",
        r"\g<1>100000000",
    ),
    "lanelet point x 1e9": xml_sub(r"(<leftBound>\s*<point>\s*<x>)[^<]+", r"\g<1>1e9"),
    "lanelet point x nan": xml_sub(r"(<rightBound>\s*<point>\s*<x>)[^<]+", r"\g<1>nan"),
    "obstacle position x 1e7": lambda path: move_states(path, 15, 1e7),
    "obstacle position x inf": xml_sub(
        r"(<initialState>\s*<position>\s*<point>\s*<x>)[^<]+", r"\g<1>inf"
    ),
    "no lanelets": xml_sub(r"(?s)<lanelet .*?</lanelet>", "", count=0),
}


def av1_csv_edit(change):
    def edit(path: Path) -> None:
        lines = path.read_text().splitlines()
        header = lines[0].split(",")
        rows = [line.split(",") for line in lines[1:]]
        change(header, rows)
        path.write_text("\n".join([",".join(header)] + [",".join(r) for r in rows]) + "\n")

    return edit


def av1_agent_at(header, rows) -> None:
    """The AGENT (the TV) at X = 1e7 at one step of its history."""
    agent = [r for r in rows if r[header.index("OBJECT_TYPE")] == "AGENT"]
    agent[10][header.index("X")] = "1e7"


def av1_agent_jumps(header, rows) -> None:
    """The AGENT 1 km off its path at one step: inside the map, 10 000 m/s."""
    agent = [r for r in rows if r[header.index("OBJECT_TYPE")] == "AGENT"]
    agent[10][header.index("X")] = str(float(agent[10][header.index("X")]) + 1000.0)


def av1_duplicate_agent_row(header, rows) -> None:
    agent = [r for r in rows if r[header.index("OBJECT_TYPE")] == "AGENT"]
    copy = list(agent[19])
    copy[header.index("X")] = str(float(copy[header.index("X")]) + 30.0)
    rows.append(copy)


AV1_CASES = {
    "truncated csv": truncate,
    "garbage csv": garbage,
    "agent at X 1e7": av1_csv_edit(av1_agent_at),
    "agent jumps 1 km": av1_csv_edit(av1_agent_jumps),
    "agent X inf": av1_csv_edit(lambda h, rows: rows[5].__setitem__(h.index("X"), "inf")),
    "duplicated agent row": av1_csv_edit(av1_duplicate_agent_row),
}


SENSOR_CASES = {
    "successors 5 in the log map": lambda log: edit_json(
        next((log / "map").glob("*.json")), lane_field("successors", 5)
    ),
    "nan drivable-area vertex in the log map": lambda log: edit_json(
        next((log / "map").glob("*.json")), area_vertex(math.nan)
    ),
    "truncated ego poses": lambda log: truncate(log / "city_SE3_egovehicle.feather"),
}


def build(source: str, root: Path, corrupt) -> tuple[str, dict, str]:
    """(path, options, the bad unit's name) of a dataset of the good units and one bad one."""
    if source == "av2":
        for name in (*GOOD, BAD):
            copy_av2(AV2_SAMPLE, root / name)
        corrupt(root / BAD)
        return str(root), {}, BAD
    if source == "commonroad":
        root.mkdir()
        for name in GOOD:
            commonroad_copy(root, name)
        corrupt(commonroad_copy(root, BAD))
        return str(root), {"max_scenarios": 2}, BAD
    if source == "av1":
        shutil.copytree(AV1_FIXTURE / "map_files", root / "map_files")
        (root / "forecasting").mkdir()
        for name in (*GOOD, BAD):
            shutil.copy(AV1_FIXTURE / "forecasting" / "1.csv", root / "forecasting" / f"{name}.csv")
        corrupt(root / "forecasting" / f"{BAD}.csv")
        return str(root / "forecasting"), {"map_dir": str(root / "map_files")}, BAD
    if source == "av2_sensor":
        for name in (*GOOD, BAD):
            shutil.copytree(SENSOR_LOG, root / name)
        corrupt(root / BAD)
        return str(root), {"max_scenarios": 2}, BAD
    raise AssertionError(source)


# ----------------------------------------------------------------------------------------------
# Checks of what was written.


def check_scene(scene, where: str) -> None:
    """Finite where valid (`Scene.validate`) and no agent faster than `MAX_SPEED_MPS`."""
    scene.validate()
    xy = np.concatenate([np.asarray(scene.agent_xy), np.asarray(scene.future_xy)], axis=1)
    valid = np.concatenate(
        [np.asarray(scene.agent_valid, bool), np.asarray(scene.future_valid, bool)], axis=1
    )
    for agent in np.flatnonzero(np.asarray(scene.agent_mask, bool)):
        steps = np.flatnonzero(valid[agent])
        if len(steps) < 2:
            continue
        speed = np.linalg.norm(np.diff(xy[agent, steps], axis=0), axis=-1) / (np.diff(steps) * DT_S)
        assert speed.max() <= sources.MAX_SPEED_MPS + 1e-3, (where, agent, speed.max())


def written_ids(out: Path) -> list[str]:
    reader = shards.ShardReader(out, scene_config=SceneConfig())
    ids = []
    for record in reader:
        check_scene(record.example.scene, record.scenario_id)
        ids.append(record.scenario_id)
    reader.close()
    return ids


def unit_of(scenario_id: str, source: str) -> str:
    if source in ("commonroad", "av2_sensor"):
        return next(name for name in (*GOOD, BAD) if scenario_id.startswith(name))
    return scenario_id


ERROR_REASONS = (
    sources.READ_ERROR,
    sources.UNEXPECTED_ERROR,
    sources.IMPLAUSIBLE,
    shards.SCENE_ERROR,
    shards.CENTRELINE_ERROR,
)
CLEAN_COUNTS: dict[str, tuple[collections.Counter, collections.Counter]] = {}


def clean_counts(source: str, tmp_path_factory) -> tuple[collections.Counter, collections.Counter]:
    """Records per unit and skips per reason of a dataset with no corruption (all units good)."""
    if source not in CLEAN_COUNTS:
        root = tmp_path_factory.mktemp(f"clean_{source}")
        path, options, _ = build(source, root / "data", lambda unit: None)
        manifest = shards.preprocess(
            source, path, root / "out", options=options, workers=1, progress=False
        )
        ids = written_ids(root / "out")
        units = collections.Counter(unit_of(i, source) for i in ids)
        assert set(units) == {*GOOD, BAD}, units
        skips = collections.Counter(manifest["summary"]["skipped"]["counts"])
        assert not any(skips[reason] for reason in ERROR_REASONS), skips
        CLEAN_COUNTS[source] = units, skips
    return CLEAN_COUNTS[source]


def run_case(source: str, name: str, corrupt, tmp_path, tmp_path_factory) -> None:
    SUMMARY["tried"] += 1
    clean, clean_skips = clean_counts(source, tmp_path_factory)
    path, options, bad = build(source, tmp_path / "data", corrupt)
    try:
        manifest = shards.preprocess(
            source, path, tmp_path / "out", options=options, workers=1, progress=False
        )
    except Exception:
        SUMMARY["escaped"] += 1
        raise
    written = collections.Counter(unit_of(i, source) for i in written_ids(tmp_path / "out"))
    for good in GOOD:
        assert written[good] == clean[good], (name, written, clean)
    assert written[bad] <= clean[bad], name
    skipped = manifest["summary"]["skipped"]
    new = [  # the skips beyond those of a clean run that name the corrupt unit
        reason
        for reason, count in skipped["counts"].items()
        if count > clean_skips[reason]
        and any(bad in text for text in skipped["examples"].get(reason, []))
    ]
    assert new, (name, skipped)
    for reason in ERROR_REASONS:  # the good units have only the skips of a clean run
        texts = skipped["examples"].get(reason, [])
        assert not any(good in text for good in GOOD for text in texts), (name, skipped)
    SUMMARY["skipped with a reason"] += 1
    SUMMARY[f"reason: {', '.join(sorted(skipped['counts']))}"] += 1
    CASE_REASONS[f"{source}: {name}"] = "; ".join(
        f"[{reason}] {text}"
        for reason, texts in sorted(skipped["examples"].items())
        for text in texts
        if bad in text
    )[:300]


needs_av2 = pytest.mark.skipif(not AV2_SAMPLE.exists(), reason="AV2 sample not available")
needs_commonroad = pytest.mark.skipif(not COMMONROAD.exists(), reason="CommonRoad not available")
needs_sensor = pytest.mark.skipif(not SENSOR_LOG.exists(), reason="AV2 sensor log not available")


CORRUPTIONS = [
    pytest.param(source, name, cases[name], marks=marks, id=f"{source}: {name}")
    for source, cases, marks in (
        ("av2", AV2_CASES, needs_av2),
        ("commonroad", COMMONROAD_CASES, needs_commonroad),
        ("av1", AV1_CASES, ()),
        ("av2_sensor", SENSOR_CASES, needs_sensor),
    )
    for name in cases
]


@pytest.mark.parametrize(("source", "name", "corrupt"), CORRUPTIONS)
def test_a_corrupt_unit_is_one_skip(source, name, corrupt, tmp_path, tmp_path_factory):
    run_case(source, name, corrupt, tmp_path, tmp_path_factory)


@needs_av2
def test_size_caps_name_the_file_and_field(tmp_path):
    """The caps are errors naming the file and field (then skips), not allocations."""
    folder = copy_av2(AV2_SAMPLE, tmp_path / "x")
    edit_json(av2_files(folder)[1], centreline_vertex(1e9))
    with pytest.raises(ValueError, match=r"log_map_archive_x\.json: lane_segments\[.*centerline"):
        sources.SOURCES["av2"].load(str(folder), str(folder), {})


@needs_commonroad
@pytest.mark.parametrize("case", ["timeStepSize 1e300", "huge time/exact"])
def test_commonroad_time_grid_is_capped(case, tmp_path):
    from sdwrap.data import commonroad

    path = commonroad_copy(tmp_path, "x")
    COMMONROAD_CASES[case](path)
    with pytest.raises(ValueError, match=r"x\.xml: .*MAX_TIME_STEPS"):
        commonroad.load_scenarios(path)


def test_an_unexpected_error_is_a_skip_naming_the_type_and_line(tmp_path, monkeypatch):
    """A non-ValueError of a reader (maybe a bug) is counted with its type and line, not lost."""

    def load(path, unit, options):
        raise TypeError("'int' object is not iterable")

    fake = sources.Source("fuzzfake", "test", lambda path, options: ["u1"], load)
    monkeypatch.setitem(sources.SOURCES, "fuzzfake", fake)
    skips = sources.SkipCounter()
    assert list(sources.load_unit("fuzzfake", "", "u1", skips)) == []
    assert dict(skips.counts) == {sources.UNEXPECTED_ERROR: 1}
    (text,) = skips.examples[sources.UNEXPECTED_ERROR]
    assert text.startswith("u1: TypeError: 'int' object is not iterable (at test_reader_fuzz.py:")


@needs_av2
def test_an_unexpected_error_building_a_scene_is_a_skip(tmp_path, monkeypatch):
    """A non-ValueError while building one scene (a shapely GEOSException in the on-road check
    once ended the run and deleted the shards) is a skip naming the unit; the rest is written."""
    import shapely

    SUMMARY["tried"] += 1
    path, _, _ = build("av2", tmp_path / "data", lambda folder: None)
    real = shards.tv_future_on_road

    def on_road(scenario, num_future):
        if scenario.scenario_id == BAD:
            raise shapely.errors.GEOSException("IllegalArgumentException: point array must ...")
        return real(scenario, num_future)

    monkeypatch.setattr(labels, "tv_future_on_road", on_road)
    manifest = shards.preprocess("av2", path, tmp_path / "out", workers=1, progress=False)
    assert sorted(written_ids(tmp_path / "out")) == sorted(GOOD)
    skipped = manifest["summary"]["skipped"]
    assert skipped["counts"] == {sources.UNEXPECTED_ERROR: 1}
    (text,) = skipped["examples"][sources.UNEXPECTED_ERROR]
    assert f"{BAD} (scenario {BAD}): GEOSException: IllegalArgumentException" in text
    assert "test_reader_fuzz.py" in text  # the line that raised it
    SUMMARY["skipped with a reason"] += 1


@needs_av2
def test_the_command_line_keeps_the_good_scenes(tmp_path):
    """`python -m sdwrap.data` on good folders and one with a NaN drivable-area vertex (once a
    GEOSException that deleted the scenes written): exit 0, the skip in the summary."""
    SUMMARY["tried"] += 1
    path, _, _ = build("av2", tmp_path / "data", json_case(area_vertex(math.nan)))
    result = subprocess.run(
        [sys.executable, "-m", "sdwrap.data", "--source=av2", f"--path={path}",
         f"--output={tmp_path / 'out'}", "--workers=2", "--noprogress"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    if result.returncode:
        SUMMARY["escaped"] += 1
    assert result.returncode == 0, result.stderr[-3000:]
    assert "read error 1" in result.stdout and BAD in result.stdout + result.stderr
    assert sorted(written_ids(tmp_path / "out")) == sorted(GOOD)
    SUMMARY["skipped with a reason"] += 1


def test_zz_summary():
    """Prints the fuzz counts (pytest -s); runs last in this module."""
    print(
        f"\nreader fuzz: {SUMMARY['tried']} inputs tried, {SUMMARY['skipped with a reason']} "
        f"skipped with a reason, {SUMMARY['escaped']} escaped"
    )
    for key, count in sorted(SUMMARY.items()):
        if key.startswith("reason: "):
            print(f"  {count:3d}  {key}")
    for case, reason in CASE_REASONS.items():
        print(f"  {case}: {reason}")
    assert SUMMARY["escaped"] == 0
