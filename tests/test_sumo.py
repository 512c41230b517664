"""The embedded SUMO dataset (`sdwrap.data.sumo`): a tiny generation run into `tmp_path`.

The tiny config simulates a handful of grid towns and intersections for 80 s each and keeps
at most 40 TVs per network (60 train, 20 val, 20 test scenarios). Every scenario is 50 steps at
10 Hz, 20 of history (the last one is the current step `*`) and 30 of future:

    history            current  future (ground truth)
    o o o ... o o o o     *     o o o ... o o o      TV = agent 0, tracked at all 50 steps
    |<-- 19 steps -->|         |<---- 30 steps ---->|

A junction's internal lanes are the turning paths that join the lanes of the streets:

    e1_0 ----> :n3_4_0 ----> e7_0        lane -> via internal lane -> lane
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
import shapely
from roads import TINY_SUMO

from sdwrap.centrelines import find_centrelines
from sdwrap.data import sumo, sumo_networks
from sdwrap.scene import AgentType, build_scene

TINY = TINY_SUMO
TH, TF = TINY.num_history, TINY.num_future


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """(cache root, dataset folder, seconds taken) of the tiny config, generated once."""
    root = tmp_path_factory.mktemp("sumo_cache")
    began = time.perf_counter()
    folder = sumo.generate(TINY, cache_dir=root, workers=1, progress=False)
    return root, folder, time.perf_counter() - began


@pytest.fixture(scope="module")
def scenarios(tiny):
    root = tiny[0]
    return {split: sumo.load_split(split, TINY, cache_dir=root) for split in sumo.SPLITS}


def test_splits_have_the_configured_sizes_and_unique_ids(scenarios):
    for split in sumo.SPLITS:
        assert len(scenarios[split]) == TINY.size(split)
    ids = [s.scenario_id for split in sumo.SPLITS for s in scenarios[split]]
    assert len(set(ids)) == len(ids)


def test_scenarios_have_50_steps_and_a_tv_tracked_and_moving_throughout(scenarios):
    for split in sumo.SPLITS:
        for s in scenarios[split]:
            A = s.tracks_xy.shape[0]
            assert s.tracks_xy.shape == (A, TH + TF, 2) and s.tracks_xy.dtype == np.float64
            assert s.tracks_valid.shape == (A, TH + TF)
            assert s.num_history == TH and s.num_future == TF and s.dt_s == 0.1
            assert s.tv_index == 0 and s.tracks_valid[0].all()
            path_m = np.sum(np.linalg.norm(np.diff(s.tracks_xy[0], axis=0), axis=1))
            assert path_m >= TINY.min_tv_path_m
            assert np.all(s.agent_types == AgentType.VEHICLE)
            assert len(s.agent_ids) == A and len(set(s.agent_ids)) == A
            # Every agent is seen at least once; unseen steps are zeros.
            assert s.tracks_valid.any(axis=1).all()
            assert np.all(s.tracks_xy[~s.tracks_valid] == 0.0)


def test_tracks_carry_tracking_noise(scenarios):
    """Second differences of a smooth SUMO track are millimetres; with 0.1 m white noise they
    are about sqrt(6) * 0.1 m = 0.24 m per axis."""
    second = np.concatenate(
        [np.diff(s.tracks_xy[0], n=2, axis=0).ravel() for s in scenarios["train"]]
    )
    assert 0.15 < np.std(second) < 0.4


def test_generation_is_deterministic_from_the_seed(tiny, scenarios, tmp_path):
    """A second cache folder, built with two worker processes, holds identical scenarios."""
    folder = sumo.generate(TINY, cache_dir=tmp_path, workers=2, progress=False)
    assert folder.name == tiny[1].name
    for split in sumo.SPLITS:
        again = sumo.load_split(split, TINY, cache_dir=tmp_path)
        assert [s.scenario_id for s in again] == [s.scenario_id for s in scenarios[split]]
        for a, b in zip(again, scenarios[split], strict=True):
            np.testing.assert_array_equal(a.tracks_xy, b.tracks_xy)
            np.testing.assert_array_equal(a.tracks_valid, b.tracks_valid)
            assert a.agent_ids == b.agent_ids
            assert sorted(a.lanes) == sorted(b.lanes)
            assert shapely.equals_exact(a.drivable_area, b.drivable_area, 0.0)


def test_a_second_call_reuses_the_cache(tiny, monkeypatch):
    root, folder, _ = tiny
    stamps = {p: p.stat().st_mtime_ns for p in folder.rglob("*.npz")}

    def no_simulation(task):
        raise AssertionError("generate() simulated a network although the dataset is cached")

    monkeypatch.setattr(sumo, "generate_network", no_simulation)
    began = time.perf_counter()
    assert sumo.generate(TINY, cache_dir=root, workers=1, progress=False) == folder
    assert time.perf_counter() - began < 1.0
    assert {p: p.stat().st_mtime_ns for p in folder.rglob("*.npz")} == stamps


def test_a_changed_setting_rebuilds_into_a_new_folder(tiny, scenarios):
    root, folder, _ = tiny
    noisier = dataclasses.replace(TINY, noise_white_m=0.3, num_val=0, num_test=0)
    assert sumo.config_hash(noisier) != sumo.config_hash(TINY)
    other = sumo.generate(noisier, cache_dir=root, workers=1, progress=False)
    assert other != folder and (other / "manifest.json").exists()
    rebuilt = sumo.load_split("train", noisier, cache_dir=root)
    assert len(rebuilt) == noisier.num_train
    # Same simulation and selection, different noise: the same TVs, moved a little.
    first, again = scenarios["train"][0], rebuilt[0]
    assert first.agent_ids[0] == again.agent_ids[0]
    offset = np.linalg.norm(first.tracks_xy[0] - again.tracks_xy[0], axis=-1)
    assert 0.0 < np.mean(offset) < 1.5


def test_tv_future_waypoints_lie_on_the_drivable_area(tiny, scenarios):
    on = total = 0
    for split in sumo.SPLITS:
        for s in scenarios[split]:
            future = s.tracks_xy[0, TH:]
            on += int(np.sum(shapely.intersects_xy(s.drivable_area, future[:, 0], future[:, 1])))
            total += TF
    assert on / total >= 0.99
    result = sumo.summary(TINY, cache_dir=tiny[0], print_summary=False)
    for split in sumo.SPLITS:
        assert result[split]["on_road_share"] >= 0.99


def test_lanes_include_internal_junction_lanes_with_successors(scenarios):
    """Internal lanes (ids starting with ':') sit between a lane and its successor lane; every
    link is mirrored, ends meet starts, and neighbours are lanes of the same edge."""
    seen_maps = {}
    for s in scenarios["train"] + scenarios["val"]:
        seen_maps[id(s.lanes)] = s.lanes
    for lanes in seen_maps.values():
        internal = [lane for k, lane in lanes.items() if k.startswith(":")]
        assert internal, "a network without internal lanes"
        assert all(lane.successors and lane.predecessors for lane in internal)
        assert any(lane.is_intersection for lane in internal)
        via = 0
        for lane_id, lane in lanes.items():
            assert lane.width_m > 2.5
            for succ in lane.successors:
                assert lane_id in lanes[succ].predecessors
                gap = np.linalg.norm(lane.centreline_xy[-1] - lanes[succ].centreline_xy[0])
                assert gap < 0.1
                via += (not lane_id.startswith(":")) and succ.startswith(":")
            for neighbour in (lane.left_neighbour, lane.right_neighbour):
                if neighbour is not None:
                    assert neighbour.rsplit("_", 1)[0] == lane_id.rsplit("_", 1)[0]
        assert via > 0


def test_build_scene_works_on_every_scenario(scenarios):
    for split in sumo.SPLITS:
        for s in scenarios[split]:
            scene = build_scene(s)
            assert bool(scene.agent_mask[0]) and scene.agent_valid[0].all()
            assert scene.future_valid[0].all()
            assert scene.lane_mask.sum() > 0 and scene.drivable_edge_mask.sum() > 0


def test_find_centrelines_finds_a_centreline_for_most_tvs(scenarios):
    found = [
        not bool(find_centrelines(build_scene(s)).is_fallback)
        for split in sumo.SPLITS
        for s in scenarios[split]
    ]
    share = float(np.mean(found))
    print(f"TVs with at least one lane centreline: {share:.1%} of {len(found)}")
    assert share >= 0.85


def test_summary_reports_counts_mix_and_skip_reasons(tiny, capsys):
    root, folder, seconds = tiny
    result = sumo.summary(TINY, cache_dir=root)
    printed = capsys.readouterr().out
    assert "turning or curving" in printed and "skipped candidates" in printed
    assert 0 < result["seconds"] <= seconds
    for split in sumo.SPLITS:
        r = result[split]
        assert r["num_scenarios"] == TINY.size(split)
        assert sum(r["mix"].values()) == r["num_scenarios"]
        assert set(r["mix"]) == set(sumo.CATEGORIES)
        assert 0.0 <= r["turning_share"] <= 1.0
        assert r["skips"]["tv_not_tracked_all_steps"] > 0
    labels = sumo.load_labels("train", TINY, cache_dir=root)
    assert len(labels["category"]) == TINY.num_train
    assert result["train"]["mix"]["turn"] == int(np.sum(labels["category"] == 0))


@pytest.mark.parametrize("kind", sumo_networks.NETWORK_KINDS)
def test_every_network_kind_builds_a_map_that_covers_its_lanes(kind, tmp_path):
    spec = sumo_networks.make_network(kind, np.random.default_rng([11, 0]))
    assert spec.trip_pairs(), "traffic needs a way in and out"
    net_map = sumo_networks.read_network_map(sumo_networks.build_net(spec, tmp_path))
    assert any(k.startswith(":") for k in net_map.lanes)
    points = np.concatenate([lane.centreline_xy for lane in net_map.lanes.values()])
    assert shapely.intersects_xy(net_map.drivable_area, points[:, 0], points[:, 1]).all()
    assert net_map.drivable_area.geom_type in ("Polygon", "MultiPolygon")


def test_curves_have_radii_from_15_to_300_metres():
    radii = []
    for seed in range(30):
        spec = sumo_networks.make_network("curves", np.random.default_rng([seed, 5]))
        for edge in spec.edges.values():
            xy = edge.shape_xy
            if len(xy) >= 3:
                a, b, c = xy[0], xy[len(xy) // 2], xy[-1]
                # The circumradius of three points of the arc.
                ab, bc, ca = np.linalg.norm(a - b), np.linalg.norm(b - c), np.linalg.norm(c - a)
                cross = abs((b - a)[0] * (c - a)[1] - (b - a)[1] * (c - a)[0])
                radii.append(ab * bc * ca / (2 * cross))
    assert min(radii) < 25 and max(radii) > 200
    assert 14.9 < min(radii) and max(radii) < 300.1


def test_selection_quota_gives_what_a_scarce_category_lacks_to_the_others():
    mix = dict(TINY.target_mix)
    available = {"turn": 3, "curve": 100, "lane_change": 100, "junction_straight": 0}
    available["straight"] = 100
    quota = sumo._allocate(50, mix, available)
    assert sum(quota.values()) == 50
    assert quota["turn"] == 3 and quota["junction_straight"] == 0
    assert quota["straight"] > quota["lane_change"] >= quota["curve"] > 0


def test_config_rejects_an_unknown_network_kind():
    with pytest.raises(ValueError, match="network_kinds"):
        sumo.SumoConfig(network_kinds=("moon",), network_weights=(1.0,))


@pytest.mark.slow
def test_a_medium_run_keeps_tvs_on_road_and_turning(tmp_path):
    """All four kinds, 1,000 training scenarios: >= 99% of TV future waypoints on the drivable
    area and a real sample's share of turning or curving TVs (the target mix's 13%, give or
    take what a network lacks)."""
    config = sumo.SumoConfig(seed=1, num_train=1000, num_val=0, num_test=0)
    result = sumo.summary(config, cache_dir=tmp_path, print_summary=True)
    assert result["train"]["num_scenarios"] == 1000
    assert result["train"]["on_road_share"] >= 0.99
    assert 0.08 <= result["train"]["turning_share"] <= 0.3
    found = [
        not bool(find_centrelines(build_scene(s)).is_fallback)
        for s in sumo.load_split("train", config, cache_dir=tmp_path)[::5]
    ]
    assert np.mean(found) >= 0.9
