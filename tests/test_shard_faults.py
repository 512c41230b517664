"""Faults of the shard cache, injected: a full disk while writing (in the ArrayRecord writer, in
fsync, in the manifest write, from the command line), an edited manifest, and damaged shards in
a `prepared_shards` cache. Each must give one clear message and leave nothing partial behind.
"""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from array_record.python import array_record_module
from test_shards import HAND_BUILT, SMALL, hand_built_records

from sdwrap.data import shard_writer, shards, sources
from sdwrap.training import data as training_data

REPO = Path(__file__).resolve().parents[1]
needs_dev_full = pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full")


@pytest.fixture(scope="module")
def records():
    return hand_built_records(SMALL)


UNKNOWN_NEED = r"needs more than the [\d.]+ MB made before the disk filled"


def no_space_pattern(directory: Path, need: str = r"needs about [\d.]+ MB") -> str:
    return (
        rf"^no space left on device writing shards to {re.escape(str(directory))}: {need}, "
        r"[\d.]+ MB free \(this run's shards were deleted\)$"
    )


def assert_one_clear_error(error: shards.NoSpaceError) -> None:
    assert isinstance(error, OSError) and error.errno == errno.ENOSPC
    assert "\n" not in str(error)
    # No second traceback: the low-level error is neither the cause nor the shown context.
    assert error.__cause__ is None and error.__suppress_context__


class FullDiskWriter:
    """Stands in for `ArrayRecordWriter`. Shards `full_from` on go to /dev/full through a
    symlink at the shard's temporary name: a real ENOSPC from the C++ writer (a RuntimeError),
    and a temporary file to clean up. With `fail_write` instead, that write (counted over all
    shards) raises ENOSPC as a Python OSError."""

    real = array_record_module.ArrayRecordWriter

    def __init__(self, full_from: int = 0, fail_write: int = 0):
        self.full_from, self.fail_write = full_from, fail_write
        self.opened = self.written = 0
        self.writer = None

    def __call__(self, path: str, options: str):
        if self.opened >= self.full_from and not self.fail_write:
            os.symlink("/dev/full", path)
        self.opened += 1
        self.writer = self.real(path, options)
        return self

    def write(self, data: bytes) -> None:
        self.written += 1
        if self.written == self.fail_write:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.writer.write(data)

    def close(self) -> None:
        self.writer.close()


# ----------------------------------------------------------------------------------------------
# A full disk while writing.


@needs_dev_full
@pytest.mark.parametrize(
    "full_from, fail_write, sized",
    [(1, 0, True), (0, 0, False), (0, 3, True)],
    ids=["second-shard-dev-full", "first-shard-dev-full-unsized", "python-oserror-on-write"],
)
def test_a_full_disk_in_the_writer_is_one_error_and_leaves_nothing(
    tmp_path, monkeypatch, records, full_from, fail_write, sized
):
    monkeypatch.setattr(
        array_record_module, "ArrayRecordWriter", FullDiskWriter(full_from, fail_write)
    )
    out = tmp_path / "out"
    with pytest.raises(shards.NoSpaceError) as caught:
        shards.write_shards(
            records if sized else iter(records), out, scene_config=SMALL, records_per_shard=2
        )
    # A list says how far the run got, so the space it needs is estimated; a stream does not.
    need = r"needs about [\d.]+ MB" if sized else UNKNOWN_NEED
    assert re.match(no_space_pattern(out, need), str(caught.value)), str(caught.value)
    assert_one_clear_error(caught.value)
    assert sorted(os.listdir(out)) == []  # no shard, no .tmp file (nor its symlink), no manifest


@pytest.mark.parametrize("fail_at", [1, 2], ids=["shard-fsync", "manifest-fsync"])
def test_enospc_in_fsync_leaves_nothing(tmp_path, monkeypatch, records, fail_at):
    real_fsync, calls = os.fsync, []

    def fsync(fd):
        calls.append(fd)
        if len(calls) == fail_at:  # 1: the shard's digest, 2: the manifest
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_fsync(fd)

    monkeypatch.setattr(shard_writer.os, "fsync", fsync)
    with pytest.raises(shards.NoSpaceError) as caught:
        shards.write_shards(records, tmp_path, scene_config=SMALL, records_per_shard=10)
    assert re.match(no_space_pattern(tmp_path), str(caught.value)), str(caught.value)
    assert_one_clear_error(caught.value)
    assert sorted(os.listdir(tmp_path)) == []


def register_fake_source(monkeypatch=None) -> None:
    """Source 'fake': one unit per hand-built scenario, read in this process."""

    def load(path, unit, options):
        del path, options
        sc = HAND_BUILT[unit]()
        sc.scenario_id = unit
        return sources.ReadResult([sc])

    fake = sources.Source("fake", "test", lambda path, options: list(HAND_BUILT), load)
    if monkeypatch is None:
        sources.SOURCES["fake"] = fake
    else:
        monkeypatch.setitem(sources.SOURCES, "fake", fake)


@needs_dev_full
def test_preprocess_on_a_full_disk(tmp_path, monkeypatch):
    register_fake_source(monkeypatch)
    monkeypatch.setattr(array_record_module, "ArrayRecordWriter", FullDiskWriter(1))
    with pytest.raises(shards.NoSpaceError) as caught:
        shards.preprocess(
            "fake", "x", tmp_path, scene_config=SMALL, workers=1, records_per_shard=2,
            progress=False,
        )  # fmt: skip
    assert re.match(no_space_pattern(tmp_path), str(caught.value)), str(caught.value)
    assert_one_clear_error(caught.value)
    assert sorted(os.listdir(tmp_path)) == []


FULL_DISK_CLI = """
import sys
sys.path.insert(0, {tests!r})
from absl import app
from array_record.python import array_record_module
import test_shard_faults as faults
faults.register_fake_source()
array_record_module.ArrayRecordWriter = faults.FullDiskWriter(0)
from sdwrap.data import __main__ as cli
app.run(cli.main, argv=["sdwrap.data", "--source=fake", "--path=x", "--output={out}",
                        "--workers=1", "--noprogress"])
"""


@needs_dev_full
def test_the_command_line_on_a_full_disk(tmp_path):
    out = tmp_path / "out"
    code = FULL_DISK_CLI.format(tests=str(Path(__file__).parent), out=str(out))
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300
    )
    assert result.returncode != 0
    last = result.stderr.strip().splitlines()[-1]
    # The message alone, on the last line.
    message = last.removeprefix("error: ")
    assert re.match(no_space_pattern(out), message), result.stderr
    assert "Traceback" not in result.stderr
    assert not out.exists()  # the run created it, so a failed run removes it


# ----------------------------------------------------------------------------------------------
# An edited manifest.


def test_an_edited_manifest_is_refused(tmp_path, records):
    shards.write_shards(records, tmp_path, scene_config=SMALL, records_per_shard=2)
    path = tmp_path / shards.MANIFEST_NAME
    text = path.read_text()
    manifest = json.loads(text)
    path.write_text(json.dumps(manifest, indent=4))  # reformatted: same content, still valid
    assert len(shards.ShardReader(tmp_path)) == 5

    mismatch = rf"^{re.escape(str(path))}: manifest checksum mismatch \(edited or damaged\); "
    mismatch += rf"delete {re.escape(str(tmp_path))} to rebuild it$"
    doubled = dict(manifest, shards=manifest["shards"] + manifest["shards"][:1])
    doubled["num_records"] += 2
    path.write_text(json.dumps(doubled, indent=1))
    with pytest.raises(shards.ShardError, match=mismatch):
        shards.ShardReader(tmp_path)

    sha = manifest["shards"][1]["sha256"]  # one character of one shard's SHA-256 changed
    path.write_text(text.replace(sha, ("0" if sha[0] != "0" else "1") + sha[1:]))
    with pytest.raises(shards.ShardError, match=mismatch):
        shards.ShardReader(tmp_path)

    # Listed twice with a matching checksum (recomputed by hand, say): still refused.
    doubled["checksum"] = shard_writer._manifest_checksum(doubled)
    path.write_text(json.dumps(doubled, indent=1))
    with pytest.raises(shards.ShardError, match=r"manifest.json: shard\(s\) listed more than once: "
                       r"scenes-00000.array_record; delete .* to rebuild it$"):  # fmt: skip
        shards.ShardReader(tmp_path)

    # A version-1 manifest (no checksum) is refused by its version: caches are rebuilt.
    old = {k: v for k, v in manifest.items() if k != "checksum"} | {"format_version": 1}
    path.write_text(json.dumps(old, indent=1))
    with pytest.raises(shards.ShardError, match="format version 1, this sdwrap reads 2"):
        shards.ShardReader(tmp_path)


# ----------------------------------------------------------------------------------------------
# Damage in a prepared_shards cache.


def prepare(**kwargs) -> Path:
    return training_data.prepared_shards(
        "fake:x", "all", scene_config=SMALL, workers=1, progress=False, **kwargs
    )


def test_a_damaged_cache_is_rebuilt_or_named(tmp_path, monkeypatch, capsys):
    register_fake_source(monkeypatch)
    monkeypatch.setenv("SDWRAP_CACHE", str(tmp_path))
    directory = prepare()
    manifest_path = directory / shards.MANIFEST_NAME
    shard = directory / "scenes-00000.array_record"
    assert len(shards.ShardReader(directory)) == 5
    assert prepare() == directory and capsys.readouterr().err == ""  # a valid cache is reused

    # An edited manifest: rebuilt, with a message that names it.
    manifest = json.loads(manifest_path.read_text())
    manifest["shards"] *= 2
    manifest_path.write_text(json.dumps(manifest))
    assert prepare() == directory
    err = capsys.readouterr().err
    assert f"rebuilding the shard cache {directory}: {manifest_path}: manifest checksum " in err
    assert "delete" not in err  # it is being rebuilt; nothing for the user to do
    assert len(list(shards.ShardReader(directory, verify_checksums=True))) == 5

    # A truncated shard: rebuilt.
    shard.write_bytes(shard.read_bytes()[:1000])
    assert prepare() == directory
    assert f"rebuilding the shard cache {directory}: {shard}: truncated" in capsys.readouterr().err
    assert len(list(shards.ShardReader(directory, verify_checksums=True))) == 5

    # Damaged bytes of the same size: only reading finds them; the error says what to delete.
    data = bytearray(shard.read_bytes())
    data[100:110] = bytes(b ^ 0xFF for b in data[100:110])
    shard.write_bytes(bytes(data))
    assert prepare() == directory
    with pytest.raises(shards.ShardError, match=rf"^{re.escape(str(shard))}: .*; delete "
                       rf"{re.escape(str(directory))} to rebuild it$") as caught:  # fmt: skip
        list(shards.ShardReader(directory))
    assert "Corrupted" in str(caught.value)  # array_record's own diagnosis comes along
    shutil.rmtree(directory)
    assert prepare() == directory
    assert len(list(shards.ShardReader(directory, verify_checksums=True))) == 5
