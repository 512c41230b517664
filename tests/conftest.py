"""Shared fixtures: a tiny SUMO dataset and its scene shards, built once per test session."""

import dataclasses
import os
import tempfile

import jax
import pytest
from roads import TINY_SUMO

from sdwrap.data import shards

# Tests train and evaluate the same small functions many times: compile each once per session
# (and share the cache with the subprocesses the tests start).
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="sdwrap-jax-cache-"))
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


@pytest.fixture(scope="session")
def tiny_shards(tmp_path_factory):
    """{'train': dir, 'val': dir}: shard directories of the tiny SUMO dataset's splits, its
    networks simulated by the shard pipeline's reader in this process."""
    root = tmp_path_factory.mktemp("tiny_sumo")
    fields = dataclasses.asdict(TINY_SUMO)
    out = {}
    for split in ("train", "val"):
        out[split] = root / f"shards_{split}"
        shards.preprocess(
            "sumo", "", out[split], options={"split": split, **fields}, workers=1,
            progress=False,
        )  # fmt: skip
    return out
