"""The embedded SUMO dataset (`sdwrap.data.sumo`): a reader of the one shard pipeline.

The tiny config simulates a handful of grid towns and intersections for 80 s each and keeps
at most 40 TVs per network (60 train, 20 val, 20 test scenarios). Every scenario is 50 steps at
10 Hz, 20 of history (the last one is the current step `*`) and 30 of future:

    history            current  future (ground truth)
    o o o ... o o o o     *     o o o ... o o o      TV = agent 0, tracked at all 50 steps
    |<-- 19 steps -->|         |<---- 30 steps ---->|

A junction's internal lanes are the turning paths that join the lanes of the streets:

    e1_0 ----> :n3_4_0 ----> e7_0        lane -> via internal lane -> lane

Each network of a split is one unit of `shards.preprocess`, simulated when it is read; the
split is full at `SumoConfig.size(split)` scenes.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
import shapely
from roads import TINY_SUMO

from sdwrap.centrelines import find_centrelines
from sdwrap.data import (
    shards,
    sources,
    sumo,
    sumo_map,
    sumo_network_spec,
    sumo_networks,
    sumo_selection,
)
from sdwrap.scene import AgentType, build_scene

TINY = TINY_SUMO
TH, TF = TINY.num_history, TINY.num_future
FIELDS = dataclasses.asdict(TINY)


def preprocess(split: str, out, config=TINY, workers: int = 1) -> dict:
    options = {"split": split, **dataclasses.asdict(config)}
    return shards.preprocess(
        "sumo", "", out, options=options, workers=workers, progress=False, overwrite=True
    )


@pytest.fixture(scope="module")
def scenarios():
    """{split: [Scenario]} of the tiny config, simulated in this process (`sumo.iter_split`)."""
    return {split: list(sumo.iter_split(split, TINY)) for split in sumo.SPLITS}


@pytest.fixture(scope="module")
def test_shards(tmp_path_factory):
    """(directory, manifest) of the tiny config's test split, in one worker process."""
    out = tmp_path_factory.mktemp("sumo_test_split")
    return out, preprocess("test", out)


def assert_same_records(a_dir, b_dir) -> None:
    a, b = list(shards.ShardReader(a_dir)), list(shards.ShardReader(b_dir))
    assert [r.scenario_id for r in a] == [r.scenario_id for r in b]
    for x, y in zip(a, b, strict=True):
        assert x.source == y.source and x.labels == y.labels
        for u, v in zip(jax.tree.leaves(x.example), jax.tree.leaves(y.example), strict=True):
            np.testing.assert_array_equal(u, v)


def test_splits_have_the_configured_sizes_and_unique_ids(scenarios, tiny_shards, test_shards):
    for split in sumo.SPLITS:
        assert len(scenarios[split]) == TINY.size(split)
    ids = [s.scenario_id for split in sumo.SPLITS for s in scenarios[split]]
    assert len(set(ids)) == len(ids)
    # The shard pipeline writes the same scenes, in the same order.
    dirs = {**tiny_shards, "test": test_shards[0]}
    for split, folder in dirs.items():
        reader = shards.ShardReader(folder)
        assert len(reader) == TINY.size(split)
        assert [r.scenario_id for r in reader] == [s.scenario_id for s in scenarios[split]]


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


def test_shards_do_not_depend_on_the_number_of_workers(tiny_shards, tmp_path):
    """The val split built by two worker processes (each simulating networks) holds the
    records the one-process build holds, byte for byte in every array and label."""
    manifest = preprocess("val", tmp_path / "two", workers=2)
    assert manifest["summary"]["workers"] == 2
    assert_same_records(tiny_shards["val"], tmp_path / "two")


def test_a_changed_setting_changes_the_cache_key_and_the_scenes(scenarios):
    noisier = dataclasses.replace(TINY, noise_white_m=0.3, num_val=0, num_test=0)
    key = sources.SOURCES["sumo"].cache_key
    assert key({"split": "train", **FIELDS}) != key(
        {"split": "train", **dataclasses.asdict(noisier)}
    )
    assert key({"split": "train", **FIELDS}) == key({"split": "val", **FIELDS})
    rebuilt = list(sumo.iter_split("train", noisier))
    assert len(rebuilt) == noisier.num_train
    # Same simulation and selection, different noise: the same TVs, moved a little.
    first, again = scenarios["train"][0], rebuilt[0]
    assert first.agent_ids[0] == again.agent_ids[0]
    offset = np.linalg.norm(first.tracks_xy[0] - again.tracks_xy[0], axis=-1)
    assert 0.0 < np.mean(offset) < 1.5


def test_tv_future_waypoints_lie_on_the_drivable_area(scenarios, tiny_shards):
    on = total = 0
    for split in sumo.SPLITS:
        for s in scenarios[split]:
            on += int(shards.tv_future_on_road(s, TF).sum())
            total += TF
    assert on / total >= 0.99
    for folder in tiny_shards.values():
        on, total = shards.read_manifest(folder)["summary"]["tv_future_on_road"]
        assert total == TF * len(shards.ShardReader(folder)) and on / total >= 0.99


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


def test_the_manifest_counts_the_unusable_candidates_and_the_records_carry_the_labels(
    tiny_shards, scenarios
):
    manifest = shards.read_manifest(tiny_shards["train"])
    summary = manifest["summary"]
    assert summary["written"] == TINY.num_train
    assert summary["skipped"]["counts"]["tv_not_tracked_all_steps"] > 0
    assert set(summary["skipped"]["counts"]) <= {
        "tv_not_tracked_all_steps", "tv_jump_or_teleport", "tv_not_moving", "road_ends_ahead",
    }  # fmt: skip
    assert 1 <= summary["units"] <= len(sumo.network_units({"split": "train", **FIELDS}))
    records = list(shards.ShardReader(tiny_shards["train"]))
    for record, scenario in zip(records, scenarios["train"], strict=True):
        assert record.labels == scenario.labels
        assert record.labels["selection_category"] in sumo.CATEGORIES
        assert record.source == scenario.source and record.source.startswith("sumo:")
        assert 0 < record.labels["current_time_s"] < TINY.warmup_s + TINY.sim_duration_s
    mix = {c: sum(r.labels["selection_category"] == c for r in records) for c in sumo.CATEGORIES}
    assert sum(mix.values()) == TINY.num_train and len([c for c in mix if mix[c]]) >= 2


def test_a_failed_network_is_a_counted_skip_and_the_next_ones_fill_the_split(
    scenarios, tmp_path, monkeypatch
):
    """Val network 0 fails in its simulation: a skip with its reason and error; the split still
    has its size, from the networks after it, each scene as that network gives it."""
    simulate, calls = sumo.simulate, []

    def fail_first(*args):  # in this process: one worker, networks read in index order
        calls.append(args)
        if len(calls) == 1:
            raise RuntimeError("sumo exited with code 1 (injected)")
        return simulate(*args)

    monkeypatch.setattr(sumo, "simulate", fail_first)
    manifest = preprocess("val", tmp_path / "val")
    skipped = manifest["summary"]["skipped"]
    assert skipped["counts"]["network_failed_simulation"] == 1
    (example,) = skipped["examples"]["network_failed_simulation"]
    assert example.startswith("val/00000: ") and "injected" in example
    ids = [r.scenario_id for r in shards.ShardReader(tmp_path / "val")]
    assert len(ids) == TINY.num_val and not any("-val-00000-" in i for i in ids)
    kept = {s.scenario_id for s in scenarios["val"] if "-val-00000-" not in s.scenario_id}
    assert kept <= set(ids)  # the other networks' scenes are kept


def test_a_split_its_networks_cannot_fill_is_an_error_and_leaves_nothing(tmp_path, monkeypatch):
    def fail(*args):
        raise OSError("no sumo binary (injected)")

    monkeypatch.setattr(sumo, "simulate", fail)
    config = dataclasses.replace(TINY, num_val=30)
    with pytest.raises(ValueError, match=r"0 of the split's 30 scenes from all its \d+ units"):
        preprocess("val", tmp_path / "out", config)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("kind", sumo_networks.NETWORK_KINDS)
def test_every_network_kind_builds_a_map_that_covers_its_lanes(kind, tmp_path):
    spec = sumo_networks.make_network(kind, np.random.default_rng([11, 0]))
    assert spec.trip_pairs(), "traffic needs a way in and out"
    net_map = sumo_map.read_network_map(sumo_network_spec.build_net(spec, tmp_path))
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
    quota = sumo_selection.allocate(50, mix, available)
    assert sum(quota.values()) == 50
    assert quota["turn"] == 3 and quota["junction_straight"] == 0
    assert quota["straight"] > quota["lane_change"] >= quota["curve"] > 0


def test_config_rejects_an_unknown_network_kind():
    with pytest.raises(ValueError, match="network_kinds"):
        sumo.SumoConfig(network_kinds=("moon",), network_weights=(1.0,))


@pytest.mark.slow
def test_a_medium_run_keeps_tvs_on_road_and_turning(tmp_path):
    """All four kinds, 1,000 training scenarios through the shard pipeline: >= 99% of TV future
    waypoints on the drivable area and a real sample's share of turning or curving TVs (the
    target mix's 13%, give or take what a network lacks)."""
    config = sumo.SumoConfig(seed=1, num_train=1000, num_val=0, num_test=0)
    manifest = preprocess("train", tmp_path, config, workers=2)
    print(shards.format_summary(manifest, tmp_path))
    assert manifest["num_records"] == 1000
    on, total = manifest["summary"]["tv_future_on_road"]
    assert on / total >= 0.99
    records = list(shards.ShardReader(tmp_path))
    turning = [r.labels["selection_category"] in ("turn", "curve") for r in records]
    assert 0.08 <= np.mean(turning) <= 0.3
    assert np.mean([not bool(r.example.centrelines.is_fallback) for r in records]) >= 0.9


def test_the_baselines_on_the_cached_records_score_as_on_the_scenarios(scenarios, tiny_shards):
    """`experiments/train.py --model=ca_sd` on sumo reads the cached val shards: the same
    metrics as building every scene and its centrelines from the simulated scenarios."""
    from sdwrap.evaluate import evaluate_baseline, evaluate_baseline_records

    records = shards.ShardReader(tiny_shards["val"])
    for model in ("ca", "ca_sd"):
        want = evaluate_baseline(model, scenarios["val"], batch_size=8, progress=False)
        got = evaluate_baseline_records(model, records, batch_size=8, progress=False)
        assert got.keys() == want.keys() and want["num_scenes"] == TINY.num_val
        for key in want:
            np.testing.assert_allclose(got[key], want[key], rtol=1e-6, err_msg=key)


def test_a_preset_is_named_by_the_data_path_and_keys_its_own_cache(tmp_path, monkeypatch):
    """`--data=sumo:city` reads the city preset; its shards live under a key of their own that
    does not depend on the working directory; an unknown preset names the known ones."""
    from sdwrap.training.data import canonical_data, shard_directory, source_options

    assert source_options("sumo", "val", "city") == {"split": "val", "preset": "city"}
    assert source_options("sumo", "val", "") == {"split": "val"}
    assert sources.path_options("sumo", "city") == {"preset": "city"}  # the CLI's --path
    assert sources.path_options("av2", "city") == {}
    assert sumo._config_and_split({"split": "val", "preset": "city"}) == (sumo.CITY, "val")
    city = shard_directory("sumo:city", "val")
    assert city != shard_directory("sumo:free_flow", "val")
    # No path is the default preset, named: one dataset, one cache, one name in run.json.
    assert sumo._config_and_split({"split": "val"}) == (sumo.CITY, "val")
    assert sumo.PRESETS[sumo.DEFAULT_PRESET] == sumo.CITY
    assert sumo._config_and_split({"split": "val", "preset": "free_flow"})[0] == sumo.SumoConfig()
    assert canonical_data("sumo:") == f"sumo:{sumo.DEFAULT_PRESET}" == "sumo:city"
    assert shard_directory("sumo:", "val") == city
    assert canonical_data("av2:some/dir") == "av2:some/dir"
    monkeypatch.chdir(tmp_path)
    assert shard_directory("sumo:city", "val") == city
    with pytest.raises(ValueError, match="'city'"):
        sumo.split_size({"split": "val", "preset": "moon"})


def test_the_city_preset_takes_standing_tvs_and_drives_slower(scenarios):
    """The tiny config's networks simulated at city speeds and traffic: TVs whose future path is
    under 2 m are the selection's "stationary" category (none in the default, which keeps
    TVs that move 5 m), and the TVs travel less over their future."""
    city_fields = {
        f: getattr(sumo.CITY, f)
        for f in (
            "speed_factor", "traffic_per_lane_range", "min_tv_path_m", "stationary_max_path_m",
            "target_mix",
        )
    }  # fmt: skip
    city = dataclasses.replace(TINY, num_val=0, num_test=0, **city_fields)
    slow = list(sumo.iter_split("train", city))
    assert len(slow) == city.num_train

    def future_m(s):
        return np.linalg.norm(s.tracks_xy[0, -1] - s.tracks_xy[0, TH - 1])

    standing = [s for s in slow if s.labels["selection_category"] == "stationary"]
    assert standing
    assert all(future_m(s) < city.stationary_max_path_m + 1.0 for s in standing)  # + noise
    assert not [s for s in scenarios["train"] if s.labels["selection_category"] == "stationary"]
    default_m = np.mean([future_m(s) for s in scenarios["train"]])
    assert np.mean([future_m(s) for s in slow]) < 0.8 * default_m
