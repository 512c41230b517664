"""The scene-attack benchmark: per-power results match a direct computation, the reductions are
the ones documented, and the script runs end to end on the real Argoverse 2 sample."""

import dataclasses
import functools
import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from roads import AV2_SAMPLE

from sdwrap import aggregate, attack, benchmark, metrics, report, zoo
from sdwrap.data.shards import ShardReader
from sdwrap.models import multipath
from sdwrap.models.constant_acceleration import ALONG_CENTRELINE, constant_acceleration
from sdwrap.training.data import epoch_batches

ROOT = Path(__file__).resolve().parents[1]
CA = benchmark.Entry("CA", lambda scene, graph: constant_acceleration(scene), False)
CA_SD = benchmark.Entry(
    "CA-SD", lambda scene, graph: constant_acceleration(scene, ALONG_CENTRELINE), True
)


@pytest.fixture(scope="module")
def smooth_turn_results(tiny_shards):
    reader = ShardReader(tiny_shards["val"])
    batches = epoch_batches(reader, 2, shuffle=False)
    first = next(iter(batches))
    results = benchmark.run(
        [CA, CA_SD], [first], variants=("gs", "up_all"), attacks=("smooth_turn",), workers=1,
        progress=False,
    )  # fmt: skip
    return results, first


def test_per_power_results_match_a_direct_computation(smooth_turn_results):
    """Scene 0 under smooth turn P = +5, recomputed by hand: perturb, predict with CA, check the
    prediction mapped back by the inverse shear against the original drivable area."""
    results, batch = smooth_turn_results
    scene = jax.tree.map(lambda x: np.asarray(x)[0], batch.example.scene)
    g = attack.SIGNED_POWERS.index(5)
    convention = attack.CONVENTIONS[results.convention]
    assert results.convention == "scene_attack"  # the default: scene-attack's own code
    perturbed, _ = attack.perturb_scene(scene, "smooth_turn", 5, config=convention)
    pred = constant_acceleration(perturbed)
    back = attack.unshear(pred.trajectories, "smooth_turn", 5)
    orp = metrics.off_road_probability(
        back, pred.probabilities, pred.mode_mask, scene.drivable_edges, scene.drivable_edge_mask
    )
    direct = metrics.prediction_metrics(pred, perturbed)
    cell = results.values[("CA", benchmark.UNWRAPPED, "smooth_turn")]
    assert cell["orp"].shape == (2, len(attack.SIGNED_POWERS))
    np.testing.assert_allclose(cell["orp"][0, g], float(orp), atol=1e-6)
    np.testing.assert_allclose(cell["min_ade"][0, g], float(direct["min_ade"]), atol=1e-4)
    original = results.values[("CA", benchmark.UNWRAPPED, benchmark.ORIGINAL)]
    unperturbed = metrics.prediction_metrics(constant_acceleration(scene), scene)
    np.testing.assert_allclose(original["orp"][0], float(unperturbed["orp"]), atol=1e-6)


def test_worst_case_is_the_max_over_powers_and_mied_is_averaged(smooth_turn_results):
    results, _ = smooth_turn_results
    cell = results.values[("CA-SD", "gs", "smooth_turn")]
    worst = results.summary("CA-SD", "gs", "smooth_turn", "worst")
    mean = results.summary("CA-SD", "gs", "smooth_turn", "mean")
    assert worst["orp_pct"] == pytest.approx(100 * np.mean(np.max(cell["orp"], -1)))
    assert worst["min_ade_m"] == pytest.approx(np.mean(np.max(cell["min_ade"], -1)))
    assert mean["min_ade_m"] == pytest.approx(np.mean(cell["min_ade"]))
    assert worst["mied_m"] == pytest.approx(np.mean(cell["mied"]))
    assert worst["min_ade_m"] >= mean["min_ade_m"]
    header, body = benchmark.table_attacks(results)
    assert header[2:] == ["smooth_turn minADE", "smooth_turn ORP", "smooth_turn MR1"]
    assert [row[0] for row in body] == ["CA", "CA-SD (greedy-sampling (uniform prior: no lane "
                                        "scorer))", "CA-SD (uniform / all)"]  # fmt: skip


def test_rows_without_ranked_modes_print_no_top1_metrics(smooth_turn_results):
    """CA's six modes weigh the same: its MR1 would be that of a tie-break, so the tables print
    '-' and the records hold None; a ranked row keeps its numbers."""
    results, _ = smooth_turn_results
    results = dataclasses.replace(results, unranked=frozenset({"CA"}))
    header, body = benchmark.table_original(results)
    mr1 = header.index("MR1 [%]")
    rows = {(row[0], row[1]): row for row in body}
    assert rows[("CA", "-")][mr1] == "-"
    assert rows[("CA-SD", "uniform / all")][mr1] != "-"
    float(rows[("CA-SD", "uniform / all")][mr1])
    _, attacks = benchmark.table_attacks(results)
    assert attacks[0][0] == "CA" and attacks[0][-1] == "-" and attacks[1][-1] != "-"
    records = benchmark.records_of(results)
    ca = [r for r in records if r["model"] == "CA"]
    assert ca and all(r["mr1_pct"] is None and r["hor_pct"] is None for r in ca)
    assert all(r["orp_pct"] is not None for r in ca)
    assert all(r["mr1_pct"] is not None for r in records if r["model"] == "CA-SD")


def test_an_entrys_ranking_ranks_every_output_it_gives(smooth_turn_results):
    """A wrapped entry's ranking is applied after each aggregation (here one that reverses the
    modes, so that it shows whatever the scene); without one the outputs are the model's own."""
    _, batch = smooth_turn_results
    scene, lines = jax.tree.map(
        lambda x: np.asarray(x)[0], (batch.example.scene, batch.example.centrelines)
    )
    reverse = functools.partial(jax.tree.map, lambda x: x[::-1])
    own = benchmark.predictions(CA_SD, ("gs", "up_all"), None, scene, lines, None)
    got = benchmark.predictions(
        dataclasses.replace(CA_SD, ranking=reverse), ("gs", "up_all"), None, scene, lines, None
    )
    assert own.keys() == got.keys() == {"gs", "up_all"}
    for v, p in own.items():
        for a, b in zip(jax.tree.leaves(got[v]), jax.tree.leaves(reverse(p)), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_learned_rows_rank_by_expected_error_and_by_hit_probability_where_scores_allow():
    """By default every learned row ranks by the expected endpoint error; by the chance of a
    hit only LaneGCN and MultiPath++ but for its mixture NLL (a density's weights keep their
    order: MultiPath++-SD at the reproduce budget); `--ranking=model` keeps every row's own."""

    def ranking(net, option=zoo.DEFAULT_RANKING):
        return zoo.Restored("lanegcn", net, None, 1.0, "cartesian", "full").entry(option).ranking

    error, hit = aggregate.rank_by_expected_error, aggregate.rank_by_hit_probability
    mixture = zoo.model("mpp", "reproduce", "sd")
    assert zoo.DEFAULT_RANKING == "expected_error"
    assert ranking(zoo.model("lanegcn", "reproduce")) is error
    assert ranking(mixture) is error
    assert ranking(zoo.model("lanegcn", "reproduce"), "hit_probability") is hit
    assert ranking(zoo.model("mpp", "reproduce"), "hit_probability") is hit  # winner-takes-all
    assert ranking(mixture, "hit_probability") is None
    with_head = dataclasses.replace(multipath.CONFIGS["small"], ranking_head=True)
    assert ranking(multipath.multipath_model(with_head), "hit_probability") is hit
    assert ranking(zoo.model("lanegcn", "reproduce"), "model") is None
    assert zoo.entry("ca", None).ranking is None and zoo.entry("ca_sd", None).ranking is None
    with pytest.raises(ValueError, match="unknown ranking 'best'"):
        zoo.entry("lanegcn", None, ranking="best")


@pytest.mark.skipif(not AV2_SAMPLE.exists(), reason="AV2 sample not available")
def test_the_script_on_the_argoverse_2_sample_keeps_ca_sd_on_the_road(tmp_path):
    """End to end: shards, perturbations, centreline search on the perturbed maps, tables, CSV,
    JSON and figures; CA-SD's worst-case ORP on every attack is at least 90% below CA's."""
    out = tmp_path / "out"
    done = subprocess.run(
        [sys.executable, "benchmarks/scene_attack.py", "--quick", f"--data=av2:{AV2_SAMPLE}",
         "--split=all", "--models=ca,ca_sd", "--table=main", f"--output_dir={out}",
         "--progress=false", "--workers=1"],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
        env={**__import__("os").environ, "SDWRAP_CACHE": str(tmp_path / "cache")},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert "## Table I: original scenes" in done.stdout
    for name in ("tables.md", "results.csv", "results.json", "fig3_perturbations.png",
                 "qualitative.png"):  # fmt: skip
        assert (out / name).stat().st_size > 0
    rows = json.loads((out / "results.json").read_text())

    def orp(model, variant, setting):
        reduce = "worst" if setting != "original" else "original"
        key = (model, variant, setting, reduce)
        (row,) = [r for r in rows if (r["model"], r["variant"], r["setting"], r["reduce"]) == key]
        return row["orp_pct"]

    assert all(r["mr1_pct"] is None for r in rows if r["model"] in ("CA", "CA-SD"))
    for setting in attack.ATTACKS:
        assert orp("CA", "-", setting) > 0
        assert orp("CA-SD", "gs", setting) <= 0.1 * orp("CA", "-", setting)


def test_the_script_names_the_rows_it_offers_on_a_typo():
    done = subprocess.run(
        [sys.executable, "benchmarks/scene_attack.py", "--models=ca,lanegcn_xx"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode != 0
    assert "lanegcn_xx" in done.stderr and "lanegcn_sd" in done.stderr and "mpp_nh" in done.stderr


def test_the_paper_tables_and_files_come_from_the_library(smooth_turn_results, tmp_path):
    """What `benchmarks/scene_attack.py` prints and writes, called as library functions."""
    from sdwrap import report

    results, _ = smooth_turn_results
    main = report.paper_tables(results, "main", "# header")
    assert main.startswith("# header")
    assert "## Table I: original scenes" in main and "mean over the 18 powers" in main
    assert "Appendix" not in main and "| CA-SD " in main
    with pytest.raises(ValueError, match="table 'nope'"):
        report.paper_tables(results, "nope", "")
    out = report.write_results(results, main, tmp_path / "out")
    records = json.loads((out / "results.json").read_text())
    assert {(r["model"], r["setting"]) for r in records} >= {
        ("CA", "original"),
        ("CA-SD", "smooth_turn"),
    }
    assert (out / "tables.md").read_text().strip() == main
    assert (out / "results.csv").read_text().count("\n") == len(records) + 1


def test_worst_by_orp_takes_every_metric_at_the_highest_orp_power(smooth_turn_results):
    results, _ = smooth_turn_results
    cell = results.values[("CA", benchmark.UNWRAPPED, "smooth_turn")]
    at = np.argmax(cell["orp"], -1)
    rows = np.arange(len(at))
    by_orp = results.summary("CA", benchmark.UNWRAPPED, "smooth_turn", "worst_by_orp")
    worst = results.summary("CA", benchmark.UNWRAPPED, "smooth_turn", "worst")
    assert by_orp["orp_pct"] == pytest.approx(worst["orp_pct"])  # the same maximum
    assert by_orp["min_ade_m"] == pytest.approx(np.mean(cell["min_ade"][rows, at]))
    assert by_orp["min_ade_m"] <= worst["min_ade_m"] + 1e-9  # one power, not the max per metric
    with pytest.raises(ValueError, match="reduce 'max'"):
        results.summary("CA", benchmark.UNWRAPPED, "smooth_turn", "max")
    records = benchmark.records_of(results)
    assert {r["reduce"] for r in records} == {"original", *benchmark.REDUCTIONS}
    assert {r["attack_convention"] for r in records} == {"scene_attack"}


def test_worst_by_orp_breaks_ties_of_float_noise_at_the_first_power():
    """Every mode off the road at several powers: ORP is a sum of probabilities, 1 +- 1e-7, so
    the highest-ORP power was whichever rounding came out largest, and a chunked evaluation of
    the same predictions picked another power and moved MR1 by a point."""
    orp = np.array([[0.5, 1.0 - 6e-8, 1.0, 1.0 + 1e-7, 0.2]])
    min_ade = np.array([[9.0, 1.0, 2.0, 3.0, 9.0]])
    results = benchmark.Results(
        values={("M", benchmark.UNWRAPPED, "smooth_turn"): {"orp": orp, "min_ade": min_ade}},
        variants={"M": (benchmark.UNWRAPPED,)},
        num_scenes=1,
        lane_prior=False,
    )
    by_orp = results.summary("M", benchmark.UNWRAPPED, "smooth_turn", "worst_by_orp")
    assert by_orp["min_ade_m"] == pytest.approx(1.0)


def test_first_batches_hold_exactly_the_first_count_scenes(tiny_shards):
    """--max_scenes=500 in batches of 16 once evaluated 512 scenes: whole batches past the count."""
    reader = ShardReader(tiny_shards["val"])
    for count, size in ((3, 2), (4, 2), (5, 16)):
        count = min(count, len(reader))
        batches = list(report.first_batches(reader, count, size))
        kept = [
            i * min(size, count) + j
            for i, b in enumerate(batches)
            for j in np.flatnonzero(np.asarray(b.example.mask))
        ]
        assert kept == list(range(count)), (count, size)


def test_rows_evaluated_one_by_one_share_the_searches_and_merge_into_the_joint_run(
    smooth_turn_results, tmp_path, monkeypatch
):
    """CA-SD then CA in two runs with a `SearchCache`, then CA-SD again: the Cartesian row
    searches nothing (it reads no centreline of a perturbed map), the second SD run takes the
    first one's searches from the cache, and the merged results are the joint run's, row for
    row; merging results of other scenes fails."""
    joint, first = smooth_turn_results
    cache = benchmark.SearchCache(tmp_path)
    kwargs = dict(
        variants=("gs", "up_all"), attacks=("smooth_turn",), workers=1, progress=False,
        search_cache=cache,
    )  # fmt: skip
    benchmark.run([CA_SD], [first], **kwargs)
    assert (cache.hits, cache.misses) == (0, 1)

    def no_search(self, scenes):
        raise AssertionError("searched again")

    monkeypatch.setattr(benchmark.CentrelineSearch, "submit", no_search)
    ca = benchmark.run([CA], [first], **kwargs)
    assert (cache.hits, cache.misses) == (0, 1)
    ca_sd = benchmark.run([CA_SD], [first], **kwargs)
    assert (cache.hits, cache.misses) == (1, 1)
    merged = benchmark.merge(ca, ca_sd)
    assert merged.variants == joint.variants and merged.unranked == joint.unranked
    assert merged.values.keys() == joint.values.keys()
    for key, got in merged.values.items():
        for metric, value in got.items():
            np.testing.assert_allclose(value, joint.values[key][metric], rtol=1e-6, err_msg=key)
    fewer = ca_sd.restrict(np.array([True, False]))
    with pytest.raises(ValueError, match="num_scenes"):
        benchmark.merge(ca, fewer)


def test_cutting_the_padded_centreline_slots_changes_no_number(smooth_turn_results, monkeypatch):
    """`fewest_centrelines` runs an SD row on as many centreline slots as the batch needs (a
    power of two) instead of N = 8: every variant's every metric, original and perturbed, is the
    same as with all eight slots (to float32 rounding: a sum over more zeros may round
    differently)."""
    _, first = smooth_turn_results
    lines = first.example.centrelines
    cut = benchmark.fewest_centrelines(lines)
    need = int(np.asarray(lines.mask).sum(-1).max())
    assert need < cut.mask.shape[-1] * 2 and cut.mask.shape[-1] < lines.mask.shape[-1]
    np.testing.assert_array_equal(cut.xy, np.asarray(lines.xy)[:, : cut.mask.shape[-1]])
    variants = ("gs", "up_all", "km")  # km: the one whose arithmetic sees candidate slots
    kwargs = dict(variants=variants, attacks=("smooth_turn",), workers=1, progress=False)
    fewer = benchmark.run([CA_SD], [first], **kwargs)
    monkeypatch.setattr(benchmark, "fewest_centrelines", lambda lines: lines)
    every = benchmark.run([CA_SD], [first], **kwargs)
    assert fewer.values.keys() == every.values.keys()
    for key, got in fewer.values.items():
        for metric, value in got.items():  # to float32 rounding of sums over other lengths
            np.testing.assert_allclose(
                value, every.values[key][metric], rtol=1e-5, atol=1e-5, err_msg=(key, metric)
            )
