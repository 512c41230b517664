"""Argoverse 1 reader on the synthetic fixture in tests/fixtures/av1 (see its README.md): no real
Argoverse 1 data can be had here."""

from __future__ import annotations

import csv
import dataclasses
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import shapely

from sdwrap.centrelines import find_centrelines
from sdwrap.data import av1, av1_map
from sdwrap.scene import AgentType, SceneConfig, build_scene

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "av1"
MAPS = FIXTURE / "map_files"
SEQUENCE = FIXTURE / "forecasting" / "1.csv"
RASTER = MAPS / "PIT_10314_driveable_area_mat_2019_05_28.npy"
SE2 = MAPS / "PIT_10314_npyimage_to_city_se2_2019_05_28.npy"
VECTOR_MAP = MAPS / "pruned_argoverse_PIT_10314_vector_map.xml"
AGENT = "00000000-0000-0000-0000-000000001234"
AV = "00000000-0000-0000-0000-000000000000"


@pytest.fixture(scope="module")
def city_map():
    return av1.load_city_map(MAPS, "PIT")


@pytest.fixture(scope="module")
def scenario(city_map):
    return av1.load_sequence(SEQUENCE, city_map)


def csv_rows(path=SEQUENCE):
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def test_reads_the_sequence(scenario):
    assert scenario.scenario_id == "1" and scenario.source == "av1"
    assert scenario.tracks_xy.shape == (4, 50, 2) and scenario.num_history == 20
    assert scenario.agent_ids[:2] == [AGENT, AV] and scenario.tv_index == 0
    assert list(scenario.agent_types) == [AgentType.VEHICLE] * 2 + [AgentType.OTHER] * 2
    assert scenario.tracks_heading is None
    # The fourth track is seen from sweep 10 to sweep 39 only (the jitter does not matter).
    assert list(scenario.tracks_valid.sum(axis=1)) == [50, 50, 50, 30]
    assert scenario.tracks_valid[3, 10:40].all()
    first = next(r for r in csv_rows() if r["OBJECT_TYPE"] == "AGENT")
    np.testing.assert_array_equal(scenario.tracks_xy[0, 0], [float(first["X"]), float(first["Y"])])
    last = [r for r in csv_rows() if r["TRACK_ID"] == AV][-1]
    np.testing.assert_array_equal(scenario.tracks_xy[1, -1], [float(last["X"]), float(last["Y"])])


def test_others_type_is_configurable(city_map):
    s = av1.load_sequence(SEQUENCE, city_map, others_type=AgentType.VEHICLE)
    assert list(s.agent_types) == [AgentType.VEHICLE] * 4
    assert av1.load_sequence(SEQUENCE, MAPS).tracks_xy.shape == (4, 50, 2)  # map from a folder


def test_city_map(city_map, scenario):
    assert len(city_map.lanes) == 7 and len(scenario.lanes) == 7
    fork = scenario.lanes["9601001"]
    assert fork.successors == ("9601002", "9601003") and fork.left_neighbour == "9601004"
    assert scenario.lanes["9601004"].right_neighbour == "9601001"
    assert scenario.lanes["9601003"].predecessors == ("9601001",)
    assert scenario.lanes["9601003"].is_intersection and not fork.is_intersection
    assert all(lane.width_m == av1_map.LANE_WIDTH_M for lane in scenario.lanes.values())
    np.testing.assert_array_equal(fork.centreline_xy[[0, -1]], [[2500, 1200], [2550, 1200]])
    turn = scenario.lanes["9601003"].centreline_xy
    np.testing.assert_allclose(turn[-1], [2565, 1215], atol=1e-9)
    # A window far from every lane keeps none of them.
    assert city_map.lanes_within((0.0, 0.0, 10.0, 10.0)) == {}


def test_the_fork_gives_two_centrelines_and_the_agent_stays_on_the_road(scenario):
    found = find_centrelines(build_scene(scenario))
    assert not bool(found.is_fallback) and int(found.num_found) == 2
    for agent in (0, 1):
        future = scenario.tracks_xy[agent, scenario.num_history :]
        assert shapely.contains_xy(scenario.drivable_area, future[:, 0], future[:, 1]).all()
    area = scenario.drivable_area
    assert area.is_valid and area.geom_type == "MultiPolygon"  # the road and the parking lot
    assert sum(len(p.interiors) for p in area.geoms) == 1  # the island
    # 1432 pixels of 1 m^2 on a road 4 pixels wide: the contour cuts 1/8 m^2 off each convex
    # corner of the squares and the simplification cuts the staircases (measured: 1378 m^2).
    assert abs(area.area - np.load(RASTER).sum()) < 0.05 * np.load(RASTER).sum()


# ----------------------------------------------------------------------------------------------
# Raster to polygons.


def api_lookup(raster, city_to_image, xy):
    """argoverse-api `get_raster_layer_points_boolean`: round the city point, map it with the
    matrix to (column, row), index raster[row, column]."""
    image = np.round(xy) @ city_to_image[:2, :2].T + city_to_image[:2, 2]
    col, row = image.astype(np.int64).T
    inside = (row >= 0) & (row < raster.shape[0]) & (col >= 0) & (col < raster.shape[1])
    out = np.zeros(len(xy), bool)
    out[inside] = raster[row[inside], col[inside]] == 1
    return out


def test_exact_polygons_match_the_api_lookup():
    raster, matrix = np.load(RASTER), np.load(SE2)
    exact = av1_map.raster_to_polygons(raster, matrix, exact=True)
    xy = np.random.default_rng(0).uniform([2470, 1160], [2640, 1270], (20000, 2))
    np.testing.assert_array_equal(shapely.contains_xy(exact, *xy.T), api_lookup(raster, matrix, xy))


def random_raster(seed, shape=(60, 80)):
    """Blobs: smoothed noise, thresholded."""
    noise = np.random.default_rng(seed).normal(size=shape)
    for _ in range(4):
        noise = (noise + np.roll(noise, 1, 0) + np.roll(noise, -1, 0)) / 3
        noise = (noise + np.roll(noise, 1, 1) + np.roll(noise, -1, 1)) / 3
    return (noise > 0.05).astype(np.uint8)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("yaw", [0.0, 0.5])
def test_simplified_polygons_stay_within_the_tolerance(seed, yaw):
    raster = random_raster(seed)
    c, s = math.cos(yaw), math.sin(yaw)
    matrix = np.array([[c, -s, 17.0], [s, c, -5.0], [0.0, 0.0, 1.0]])  # city -> image
    exact = av1_map.raster_to_polygons(raster, matrix, exact=True)
    simple = av1_map.raster_to_polygons(raster, matrix, tolerance_m=0.5)
    contour = av1_map.raster_to_polygons(raster, matrix, tolerance_m=0.0)
    assert exact.is_valid and simple.is_valid and contour.is_valid
    assert abs(exact.area - raster.sum()) < 1e-6

    def boundary_distance(a, b):
        return shapely.hausdorff_distance(
            shapely.MultiLineString(list(shapely.get_rings(shapely.get_parts(a)))),
            shapely.MultiLineString(list(shapely.get_rings(shapely.get_parts(b)))),
        )

    assert boundary_distance(exact, contour) <= math.sqrt(2) / 4 + 1e-9
    assert boundary_distance(contour, simple) <= 0.5 + 1e-9
    assert shapely.get_num_coordinates(simple) < 0.6 * shapely.get_num_coordinates(exact)
    # Pixel membership: the pixel centre, mapped back to the city, is inside the exact polygons.
    rows, cols = np.nonzero(np.ones_like(raster))
    centres = (np.stack([cols, rows], -1) - matrix[:2, 2]) @ matrix[:2, :2]
    inside = shapely.contains_xy(exact, *centres.T)
    np.testing.assert_array_equal(inside, raster[rows, cols] == 1)


def test_slanted_road_edges_lose_their_staircase():
    rows, cols = np.mgrid[0:300, 0:300]
    diagonal = np.abs(cols - rows) < 5  # 45 degrees: the contour is a straight line
    assert shapely.get_num_coordinates(av1_map.raster_to_polygons(diagonal, np.eye(3))) <= 8
    angle = math.radians(10.0)
    road = np.abs(-math.sin(angle) * cols + math.cos(angle) * rows - 100.0) < 5.0
    matrix = np.eye(3)
    exact = av1_map.raster_to_polygons(road, matrix, exact=True)
    simple = av1_map.raster_to_polygons(road, matrix)
    # Measured: 235 -> 150 vertices at 10 degrees (a shallow staircase keeps some steps).
    assert shapely.get_num_coordinates(simple) < 0.7 * shapely.get_num_coordinates(exact)
    assert shapely.get_num_coordinates(simple) < SceneConfig().max_drivable_edges / 10


def test_window_is_cropped(city_map):
    part = city_map.drivable_area_within((2500.0, 1190.0, 2520.0, 1210.0))
    assert part.bounds[0] >= 2500 - 2 and part.bounds[2] <= 2520 + 2
    assert city_map.drivable_area_within((0.0, 0.0, 10.0, 10.0)).is_empty


def test_a_text_transform_is_read(tmp_path, scenario):
    folder = tmp_path / "map_files"
    shutil.copytree(MAPS, folder)
    (folder / SE2.name).unlink()
    np.savetxt(folder / SE2.name.replace(".npy", ".txt"), np.load(SE2))
    s = av1.load_sequence(SEQUENCE, folder)
    assert shapely.equals(s.drivable_area, scenario.drivable_area)


# ----------------------------------------------------------------------------------------------
# Bad input and skips.


def test_truncated_csv(tmp_path, city_map):
    path = tmp_path / "2.csv"
    text = SEQUENCE.read_text()
    path.write_text(text[: len(text) // 2 + 20])  # cut inside a line
    with pytest.raises(ValueError, match=r"2.csv: line \d+ has \d field\(s\), expected 6"):
        av1.load_sequence(path, city_map)
    path.write_text("")
    with pytest.raises(ValueError, match=r"2.csv: the file is empty"):
        av1.load_sequence(path, city_map)
    with pytest.raises(ValueError, match=r"3.csv: no such sequence CSV file"):
        av1.load_sequence(tmp_path / "3.csv", city_map)


def edit_rows(tmp_path, change, name="2.csv"):
    rows = csv_rows()
    fields = list(rows[0])
    rows, fields = change(rows, fields)
    path = tmp_path / name
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, fields)
        writer.writeheader()
        writer.writerows(rows)
    return path


def test_wrong_schema_is_named(tmp_path, city_map):
    def drop_x(rows, fields):
        return [{k: v for k, v in r.items() if k != "X"} for r in rows], [
            f for f in fields if f != "X"
        ]

    with pytest.raises(ValueError, match=r"2.csv: missing column\(s\) X"):
        av1.load_sequence(edit_rows(tmp_path, drop_x), city_map)

    def bad_y(rows, fields):
        rows[5]["Y"] = "north"
        return rows, fields

    with pytest.raises(ValueError, match=r"2.csv: line 7 column Y is 'north', not a number"):
        av1.load_sequence(edit_rows(tmp_path, bad_y), city_map)

    def bad_type(rows, fields):
        rows[0]["OBJECT_TYPE"] = "CAR"
        return rows, fields

    with pytest.raises(ValueError, match=r"2.csv: line 2 column OBJECT_TYPE is 'CAR'"):
        av1.load_sequence(edit_rows(tmp_path, bad_type), city_map)

    def other_city(rows, fields):
        return [{**r, "CITY_NAME": "MIA"} for r in rows], fields

    with pytest.raises(ValueError, match=r"2.csv: column CITY_NAME is 'MIA', but the map is"):
        av1.load_sequence(edit_rows(tmp_path, other_city), city_map)
    with pytest.raises(ValueError, match=r"pruned_argoverse_MIA_\*_vector_map.xml.*found none"):
        av1.load_sequence(edit_rows(tmp_path, other_city), MAPS)


def copy_maps(tmp_path):
    folder = tmp_path / "map_files"
    shutil.copytree(MAPS, folder)
    return folder


def test_missing_map_files_are_named(tmp_path):
    folder = copy_maps(tmp_path)
    (folder / RASTER.name).unlink()
    with pytest.raises(ValueError, match=r"PIT_\*_driveable_area_mat_\*.npy.*found none"):
        av1.load_city_map(folder, "PIT")
    shutil.copy(RASTER, folder)
    (folder / SE2.name).unlink()
    with pytest.raises(ValueError, match=r"no PIT_\*_npyimage_to_city_se2_\*.npy"):
        av1.load_city_map(folder, "PIT")
    np.save(folder / SE2.name, 2.0 * np.eye(3))
    with pytest.raises(ValueError, match=rf"{SE2.name}: the SE\(2\) matrix's upper left"):
        av1.load_city_map(folder, "PIT")
    with pytest.raises(ValueError, match=r"not a map folder"):
        av1.load_city_map(tmp_path / "absent", "PIT")


@pytest.mark.parametrize(
    "old, new, match",
    [
        ('<tag k="is_intersection" v="False" />', "", r"9601001 has no tag is_intersection"),
        ('<nd ref="3" />', '<nd ref="999" />', r"refers to node '999', which is not defined"),
        ('<node id="0" x="2500.0"', '<node id="0" xx="2500.0"', r"node\[0\] has no attribute x"),
        ('v="False" />', 'v="maybe" />', r"is 'maybe'; expected 'True' or 'False'"),
        ("</ArgoverseVectorMap>", "", r"not a readable Argoverse vector-map XML"),
    ],
)
def test_vector_map_errors_are_named(tmp_path, old, new, match):
    folder = copy_maps(tmp_path)
    path = folder / VECTOR_MAP.name
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1 if old.startswith("<tag") else -1))
    with pytest.raises(ValueError, match=rf"{VECTOR_MAP.name}: .*{match}"):
        av1.load_city_map(folder, "PIT")


def test_unusable_sequences_are_counted(tmp_path, city_map):
    sweeps = sorted({r["TIMESTAMP"] for r in csv_rows()}, key=float)

    def observed_only(rows, fields):  # the test split: 20 sweeps
        return [r for r in rows if r["TIMESTAMP"] in sweeps[:20]], fields

    def agent_gap(rows, fields):
        return [
            r for r in rows if not (r["OBJECT_TYPE"] == "AGENT" and r["TIMESTAMP"] == sweeps[30])
        ], fields

    short = edit_rows(tmp_path, observed_only, "short.csv")
    gap = edit_rows(tmp_path, agent_gap, "gap.csv")
    paths = [SEQUENCE, short, gap, SEQUENCE, SEQUENCE]
    result = av1.load_sequences(paths, MAPS, max_scenarios=2)
    assert len(result.scenarios) == 2
    assert result.skipped == {
        "too_few_timestamps": 1,
        "agent_not_tracked_for_window": 1,
        "over_max_scenarios": 1,
    }
    with pytest.raises(av1.SequenceSkipped, match=r"short.csv: 20 steps of 0.1 s, fewer than"):
        av1.load_sequence(short, city_map)
    test_split = av1.load_sequence(short, city_map, num_future=0)
    assert test_split.tracks_xy.shape[1] == 20 and test_split.num_future == 0


def test_a_map_of_another_city_is_refused(tmp_path, city_map):
    miami = dataclasses.replace(city_map, city="MIA")
    with pytest.raises(
        ValueError, match=r"1.csv: column CITY_NAME is 'PIT', but the map is of 'MIA'"
    ):
        av1.load_sequence(SEQUENCE, miami)
