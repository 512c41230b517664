"""`python -m sdwrap.data --runner=beam` against the multiprocessing path: the same scenes.

The input is a folder of linked copies of the real Argoverse 2 sample (`../shared/data`, never
copied into the repository; each copy's files renamed, so each has its own scenario id) plus
one unit whose parquet file is cut short, between good ones. The Beam tests are skipped where
the optional extra is not installed (pip install -e '.[beam]'); the last test runs without it.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from roads import AV2_SAMPLE

from sdwrap.data import shard_writer, shards, sources

REPO = Path(__file__).resolve().parents[1]
GOOD = ("unit_0", "unit_1", "unit_3", "unit_4")
BROKEN = "unit_2"  # sorts between good units: the skip sits inside a shard group
SUMMARY_KEYS = (
    "units", "scenarios_read", "written", "skipped", "mix", "tv_future_on_road",
    "centreline_fallbacks",
)  # fmt: skip
needs_av2 = pytest.mark.skipif(not AV2_SAMPLE.exists(), reason="no AV2 sample in ../shared/data")


@pytest.fixture(scope="module")
def beam_pipeline():
    pytest.importorskip("apache_beam")
    from sdwrap.data import beam_pipeline

    return beam_pipeline


def _unit(root: Path, name: str, *, broken: bool = False) -> None:
    """A scenario folder named `name` whose files link to (or, broken, are cut copies of) the
    sample's; the file names give the scenario id."""
    folder = root / name
    folder.mkdir(parents=True)
    for file in AV2_SAMPLE.iterdir():
        target = folder / file.name.replace(AV2_SAMPLE.name, name)
        if broken and file.suffix == ".parquet":
            target.write_bytes(file.read_bytes()[:1000])
        else:
            target.symlink_to(file.resolve())


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("beam") / "data"
    for name in GOOD:
        _unit(root, name)
    _unit(root, BROKEN, broken=True)
    return root


@pytest.fixture(scope="module")
def reference(data) -> tuple[dict, list[bytes]]:
    """The multiprocessing path's manifest and records (re-encoded, so compared byte for byte)."""
    out = data.parent / "multiprocessing"
    manifest = shards.preprocess("av2", str(data), out, workers=1, progress=False)
    return manifest, [shards.encode_record(r) for r in shards.ShardReader(out)]


def assert_same_scenes(out: Path, manifest: dict, reference: tuple[dict, list[bytes]]) -> None:
    want_manifest, want_records = reference
    reader = shards.ShardReader(out, verify_checksums=True)
    assert [shards.encode_record(r) for r in reader] == want_records
    assert [r.scenario_id for r in reader] == list(GOOD)
    for key in SUMMARY_KEYS:
        assert manifest["summary"][key] == want_manifest["summary"][key], key
    assert manifest["config_hash"] == want_manifest["config_hash"]
    assert manifest["spec"] == want_manifest["spec"]
    summary = manifest["summary"]
    assert summary["written"] == len(GOOD) and summary["units"] == len(GOOD) + 1
    assert summary["skipped"]["counts"] == {sources.READ_ERROR: 1}
    (example,) = summary["skipped"]["examples"][sources.READ_ERROR]
    assert BROKEN in example and "not a readable parquet" in example
    # Only the dataset is left: the staging folder is gone.
    names = sorted(p.name for p in out.iterdir())
    assert names == [shards.MANIFEST_NAME] + [s["file"] for s in manifest["shards"]]
    assert shards.read_manifest(out) == manifest


@needs_av2
def test_the_direct_runner_writes_the_scenes_of_the_multiprocessing_path(
    beam_pipeline, data, reference, tmp_path
):
    out = tmp_path / "beam"
    manifest = beam_pipeline.preprocess("av2", str(data), out, units_per_group=2)
    assert_same_scenes(out, manifest, reference)
    # Groups (unit_0, unit_1), (unit_2 broken, unit_3), (unit_4): one shard each.
    assert [s["num_records"] for s in manifest["shards"]] == [2, 1, 1]
    assert [s["file"] for s in manifest["shards"]] == [
        f"scenes-{k:05d}.array_record" for k in range(3)
    ]
    assert manifest["summary"]["runner"] == "beam:DirectRunner"
    text = shards.format_summary(manifest, out)
    assert "on beam:DirectRunner with 1 worker(s)" in text and "skipped 1 (read error 1)" in text
    # A group with more records than a shard holds writes more than one shard, in order.
    again = beam_pipeline.preprocess(
        "av2", str(data), out, units_per_group=5, records_per_shard=3, overwrite=True
    )
    assert_same_scenes(out, again, reference)
    assert [s["num_records"] for s in again["shards"]] == [3, 1]


@needs_av2
def test_the_command_line_with_two_worker_processes(beam_pipeline, data, reference, tmp_path):
    out = tmp_path / "beam"
    options = "--runner=DirectRunner --direct_num_workers=2 --direct_running_mode=multi_processing"
    result = subprocess.run(
        [sys.executable, "-m", "sdwrap.data", "--runner=beam", f"--beam_options={options}",
         "--source=av2", f"--path={data}", f"--output={out}", "--records_per_shard=1"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert "on beam:DirectRunner with 2 worker(s)" in result.stdout
    assert "scenes written 4 in 4 shard(s)" in result.stdout
    # The broken unit was read in a Beam worker process: its skip is in a worker's log line.
    assert any("Worker" in line and f"{BROKEN}: " in line for line in result.stderr.splitlines())
    assert_same_scenes(out, shards.read_manifest(out), reference)


@needs_av2
def test_a_failing_pipeline_or_driver_leaves_no_dataset(beam_pipeline, data, tmp_path, monkeypatch):
    out = tmp_path / "beam"
    out.mkdir()  # a folder that was there stays, empty
    finish = shards.ShardWriter._finish
    calls = []

    def failing_finish(writer):  # the second shard group to finish fails
        calls.append(writer.directory)
        if len(calls) == 2:
            raise OSError(f"simulated write error in {writer.directory}")
        finish(writer)

    monkeypatch.setattr(shards.ShardWriter, "_finish", failing_finish)
    with pytest.raises(beam_pipeline.PipelineFailed, match=rf"{out}: .*simulated write error"):
        beam_pipeline.preprocess("av2", str(data), out, units_per_group=2)
    assert len(calls) == 2 and list(out.iterdir()) == []

    monkeypatch.setattr(shards.ShardWriter, "_finish", finish)
    write = shard_writer._atomic_write_text

    def failing_manifest(path, text):  # after the shards were moved into `out`
        assert sorted(out.glob("scenes-*.array_record"))
        raise OSError(f"simulated error writing {path}")

    monkeypatch.setattr(shard_writer, "_atomic_write_text", failing_manifest)
    with pytest.raises(OSError, match="simulated error writing"):
        beam_pipeline.preprocess("av2", str(data), out, units_per_group=2)
    assert list(out.iterdir()) == []
    monkeypatch.setattr(shard_writer, "_atomic_write_text", write)
    with pytest.raises(shards.ShardError, match="no manifest"):
        shards.ShardReader(out)


def test_what_the_beam_runner_refuses(beam_pipeline, tmp_path):
    with pytest.raises(ValueError, match="fixed size.*--runner=multiprocessing"):
        beam_pipeline.preprocess("sumo", "", tmp_path / "out")
    with pytest.raises(ValueError, match="max_scenarios.*--runner=multiprocessing"):
        beam_pipeline.preprocess("av2", str(AV2_SAMPLE.parent), tmp_path / "out", max_scenarios=2)
    assert not (tmp_path / "out").exists()
    assert beam_pipeline.shard_groups(["a", "b", "c"], 2) == [(0, ["a", "b"]), (1, ["c"])]


def test_the_command_line_names_the_extra_where_beam_is_missing(tmp_path):
    """Runs with or without Beam: a None in sys.modules makes `import apache_beam` fail."""
    code = (
        "import runpy, sys; sys.modules['apache_beam'] = None; "
        "sys.argv = ['sdwrap.data'] + sys.argv[1:]; "
        "runpy.run_module('sdwrap.data', run_name='__main__')"
    )
    result = subprocess.run(
        [sys.executable, "-c", code, "--runner=beam", "--source=av2",
         f"--path={AV2_SAMPLE.parent}", f"--output={tmp_path / 'out'}"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 1, result.stderr[-3000:]
    assert "--runner=beam needs Apache Beam" in result.stderr
    assert "pip install -e '.[beam]'" in result.stderr
    assert not (tmp_path / "out").exists()
