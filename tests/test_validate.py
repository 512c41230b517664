"""Bad input gets an error that names the field and index, before anything is jitted."""

import dataclasses

import numpy as np
import pytest
from roads import graph, lane_area, line, scenario

import sdwrap
from sdwrap.scene import build_scene


def straight_scenario():
    lanes = graph(road=(line((-60, 0), (120, 0)), ()))
    return scenario(lanes, drivable=lane_area(lanes))


def test_nan_track_position_is_named_with_its_index():
    bad = straight_scenario()
    bad.tracks_xy[0, 7, 1] = np.nan
    with pytest.raises(sdwrap.InputError, match=r"tracks_xy\[0, 7, 1\]"):
        sdwrap.validate(bad)
    with pytest.raises(sdwrap.InputError, match=r"tracks_xy\[0, 7, 1\]"):
        build_scene(bad)


def test_nan_in_an_invalid_step_is_not_an_error():
    ok = straight_scenario()
    ok.tracks_valid[0, 3] = False
    ok.tracks_xy[0, 3] = np.nan
    sdwrap.validate(ok)


def test_tv_index_out_of_range_is_named():
    bad = straight_scenario()
    bad.tv_index = 5
    with pytest.raises(sdwrap.InputError, match="tv_index 5"):
        sdwrap.validate(bad)


def test_degenerate_lane_is_named():
    bad = straight_scenario()
    bad.lanes = dict(bad.lanes)
    bad.lanes["stub"] = sdwrap.Lane("stub", np.array([[1.0, 1.0], [1.0, 1.0]]))
    with pytest.raises(sdwrap.InputError, match="lane stub centreline_xy has 1 distinct"):
        sdwrap.validate(bad)


def test_tv_not_valid_at_the_current_step_is_reported():
    bad = straight_scenario()
    bad.tracks_valid[0, 19] = False
    with pytest.raises(ValueError, match="not valid at the current step 19"):
        build_scene(bad)


def test_wrong_track_shape_is_named():
    bad = straight_scenario()
    bad.tracks_xy = bad.tracks_xy[..., :1]
    with pytest.raises(sdwrap.InputError, match=r"tracks_xy has shape \(1, 50, 1\)"):
        sdwrap.validate(bad)


def test_scene_checks_name_the_field():
    scene = build_scene(straight_scenario())
    sdwrap.validate(scene)
    broken = scene.replace(lane_xy=scene.lane_xy.copy())
    broken.lane_xy[2, 1, 0] = np.inf
    with pytest.raises(sdwrap.InputError, match=r"scene.lane_xy\[2, 1, 0\]"):
        sdwrap.validate(broken)
    empty = scene.replace(agent_mask=np.zeros_like(scene.agent_mask))
    with pytest.raises(sdwrap.InputError, match="no valid TV"):
        sdwrap.validate(empty)


def test_world_coordinates_survive_the_float32_scene():
    r"""A scene 40 km from the city origin: the float32 TV frame plus the hi/lo origin restore
    world positions to well below a millimetre."""
    far = straight_scenario()
    offset = np.array([40_123.456, -7_654.321])
    far.tracks_xy = far.tracks_xy + offset
    far.lanes = {k: sdwrap.Lane(k, v.centreline_xy + offset) for k, v in far.lanes.items()}
    scene = build_scene(far)
    world = sdwrap.scene.scene_to_world(scene, scene.agent_xy[0])
    np.testing.assert_allclose(world, far.tracks_xy[0, :20], atol=1e-4)


@pytest.mark.parametrize("dt_s", [0.0, -0.1, float("nan"), float("inf")])
def test_a_time_step_that_is_not_a_positive_number_is_named(dt_s):
    bad = straight_scenario()
    bad.dt_s = dt_s
    with pytest.raises(sdwrap.InputError, match=r"dt_s is .*expected a positive finite number"):
        bad.validate()


def test_a_fractional_tv_index_is_named():
    bad = straight_scenario()
    bad.tv_index = 1.5
    with pytest.raises(sdwrap.InputError, match=r"tv_index is 1.5: expected an integer"):
        bad.validate()


def test_an_unknown_agent_type_is_named_with_its_index():
    bad = straight_scenario()
    bad.agent_types = np.array([42])
    with pytest.raises(sdwrap.InputError, match=r"agent_types\[0\] is 42: expected one of 0"):
        sdwrap.validate(bad)
    scene = build_scene(straight_scenario())
    types = scene.agent_type.copy()
    types[0] = 42
    with pytest.raises(sdwrap.InputError, match=r"scene.agent_type\[0\] is 42"):
        scene.replace(agent_type=types).validate()


def test_a_heading_that_is_nan_where_valid_is_named():
    bad = straight_scenario()
    bad.tracks_heading = np.zeros(bad.tracks_valid.shape)
    bad.tracks_heading[0, 4] = np.nan
    with pytest.raises(sdwrap.InputError, match=r"tracks_heading\[0, 4\] is nan"):
        bad.validate()


def test_a_lane_link_that_is_not_a_lane_id_is_named():
    bad = straight_scenario()
    lane = next(iter(bad.lanes.values()))
    bad.lanes = {lane.lane_id: dataclasses.replace(lane, successors=5)}
    with pytest.raises(sdwrap.InputError, match=r"lane road successors is 5"):
        bad.validate()


@pytest.mark.parametrize("field", ["lane_successors", "lane_predecessors"])
def test_a_lane_link_beyond_the_lanes_is_named_with_its_index(field):
    scene = build_scene(straight_scenario())
    links = getattr(scene, field).copy()
    links[1, 0] = 999
    with pytest.raises(sdwrap.InputError, match=rf"scene.{field}\[1, 0\] is 999: expected -1"):
        scene.replace(**{field: links}).validate()


@pytest.mark.parametrize("field", ["yaw", "origin_hi", "origin_lo"])
def test_a_nan_frame_is_named(field):
    scene = build_scene(straight_scenario())
    value = np.array(getattr(scene, field), copy=True)
    value.reshape(-1)[0] = np.nan
    with pytest.raises(sdwrap.InputError, match=rf"scene.{field}\[0\] is nan"):
        scene.replace(**{field: value}).validate()


def test_checks_import_no_scene_type():
    """`sdwrap.checks` stands alone, so `scene.py` can use it without an import circle."""
    import ast
    import inspect

    import sdwrap.checks

    tree = ast.parse(inspect.getsource(sdwrap.checks))
    imported = {
        node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module
    }
    assert not {m for m in imported if m.startswith("sdwrap")}
