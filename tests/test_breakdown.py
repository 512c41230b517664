"""Results by scene category and reweighted to another scene mix: the reweighted mean is the
category-weighted mean of the per-category means, the data's own mix gives back the plain mean,
and the benchmark keeps each scene's category."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sdwrap import benchmark, breakdown, report
from sdwrap.data.shards import CATEGORIES

STRAIGHT, LEFT = CATEGORIES.index("straight"), CATEGORIES.index("left_turn")


def results_of(categories, orp, ade, unranked=()) -> benchmark.Results:
    """Results of two entries (CA, unranked; M, ranked) on scenes of `categories`."""
    s = len(categories)
    values = {}
    for entry, scale in (("CA", 1.0), ("M", 0.5)):
        per_scene = {
            "min_ade": np.asarray(ade, np.float64) * scale,
            "min_fde": np.asarray(ade, np.float64) * 2 * scale,
            "mr1": (np.asarray(ade) > 1).astype(np.float64),
            "orp": np.asarray(orp, np.float64) * scale,
            "mied": np.ones(s),
        }
        values[(entry, benchmark.UNWRAPPED, benchmark.ORIGINAL)] = per_scene
        values[(entry, benchmark.UNWRAPPED, "smooth_turn")] = {
            k: np.stack([v, 2 * v], -1) for k, v in per_scene.items()
        }
    return benchmark.Results(
        values, {"CA": (benchmark.UNWRAPPED,), "M": (benchmark.UNWRAPPED,)}, s, False,
        frozenset(unranked), categories=np.asarray(categories, np.int32),
    )  # fmt: skip


def test_reweighting_is_the_category_weighted_mean_of_the_category_means():
    # Three straight scenes (ORP 0, 0, 0.3) and one left turn (ORP 0.8).
    results = results_of([STRAIGHT, STRAIGHT, STRAIGHT, LEFT], [0, 0, 0.3, 0.8], [1, 1, 1, 3])
    assert breakdown.shares(results)["straight"] == 0.75
    mix = {"straight": 0.9, "left_turn": 0.1}
    s, coverage = breakdown.reweighted_summary(results, "CA", "-", "original", mix)
    assert coverage == 1.0
    assert s["orp_pct"] == pytest.approx(100 * (0.9 * 0.1 + 0.1 * 0.8))
    assert s["min_ade_m"] == pytest.approx(0.9 * 1 + 0.1 * 3)
    assert s["num_scenes"] == 4
    # The attack's worst case per scene (the max over its two powers) is reweighted the same way.
    s, _ = breakdown.reweighted_summary(results, "CA", "-", "smooth_turn", mix)
    assert s["orp_pct"] == pytest.approx(2 * 100 * (0.9 * 0.1 + 0.1 * 0.8))


def test_a_category_the_data_lacks_lowers_the_coverage_and_is_left_out():
    results = results_of([STRAIGHT, STRAIGHT], [0.2, 0.4], [1, 1])
    s, coverage = breakdown.reweighted_summary(
        results, "CA", "-", "original", {"straight": 0.6, "stationary": 0.4}
    )
    assert coverage == pytest.approx(0.6)
    assert s["orp_pct"] == pytest.approx(30.0)


def test_unranked_rows_keep_no_top1_metric_and_bad_mixes_are_named():
    results = results_of([STRAIGHT, LEFT], [0.2, 0.4], [1, 2], unranked=("CA",))
    s, _ = breakdown.reweighted_summary(results, "CA", "-", "original", {"straight": 1.0})
    assert s["mr1_pct"] is None
    with pytest.raises(ValueError, match=r"unknown categories \['turn'\]"):
        breakdown.reweighted_summary(results, "CA", "-", "original", {"turn": 1.0})
    no_categories = benchmark.Results(results.values, results.variants, 2, False)
    with pytest.raises(ValueError, match="no scene categories"):
        breakdown.table_by_category(no_categories)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(st.sampled_from(range(len(CATEGORIES))), st.floats(0, 1), st.floats(0, 20)),
        min_size=1,
        max_size=30,
    )
)
def test_the_own_mix_gives_back_the_plain_summary(scenes):
    categories, orp, ade = (list(x) for x in zip(*scenes, strict=True))
    results = results_of(categories, orp, ade)
    own = breakdown.shares(results)
    for setting in ("original", "smooth_turn"):
        for reduce in ("worst", "mean"):
            plain = results.summary("M", "-", setting, reduce)
            s, coverage = breakdown.reweighted_summary(results, "M", "-", setting, own, reduce)
            assert coverage == pytest.approx(1.0)
            for key in ("orp_pct", "min_ade_m", "min_fde_m", "mr1_pct"):
                assert s[key] == pytest.approx(plain[key], rel=1e-9, abs=1e-9)


def test_the_tables_split_and_reweight_every_row():
    results = results_of([STRAIGHT, STRAIGHT, LEFT], [0.0, 0.2, 0.9], [1, 1, 4])
    header, body = breakdown.table_by_category(results)
    assert [row[:4] for row in body] == [
        ["CA", "6", "straight", "2"], ["CA", "6", "left_turn", "1"],
        ["M", "6", "straight", "2"], ["M", "6", "left_turn", "1"],
    ]  # fmt: skip
    assert body[1][header.index("ORP [%]")] == "90.0"
    assert body[1][header.index("smooth_turn ORP")] == "180.0"  # max over the powers 0.9, 1.8
    text = report.category_tables(results, {"straight": 0.5, "left_turn": 0.5}, "ref")
    assert "Reweighted to the scene mix of ref (straight 50.0%, left_turn 50.0%" in text
    assert "| CA | 6 | 2.500 | 50.0 | 50.0 |" in text  # minADE, ORP, MR1 at 50 / 50


def test_the_benchmark_keeps_each_scene_category(tiny_shards):
    from sdwrap.data.shards import ShardReader
    from sdwrap.models.constant_acceleration import constant_acceleration
    from sdwrap.training.data import epoch_batches

    first = next(iter(epoch_batches(ShardReader(tiny_shards["val"]), 3, shuffle=False)))
    ca = benchmark.Entry("CA", lambda scene, graph: constant_acceleration(scene), False)
    results = benchmark.run([ca], [first], attacks=(), workers=1, progress=False)
    np.testing.assert_array_equal(results.categories, np.asarray(first.example.category))
    parts = breakdown.by_category(results)
    assert sum(r.num_scenes for r in parts.values()) == results.num_scenes
