"""The printed results of the benchmark and of a training run, as functions tests can call: the
paper's tables from `sdwrap.benchmark.Results`, the files they are written to, and the short
original / perturbed report that ends a training run. The entry points (`experiments/train.py`,
`benchmarks/scene_attack.py`) only parse flags and call these.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sdwrap import attack, benchmark, breakdown
from sdwrap.data.shards import ShardReader
from sdwrap.training.data import epoch_batches

MAIN_VARIANTS = ("gs", "up_all", benchmark.UNWRAPPED)
ABLATION_VARIANTS = ("gs", "up_all", "privileged", "ls", "km", "up")
TABLES = ("main", "ablation", "all")
REDUCTION_TITLES = {
    "worst": "worst case per scene over the 18 powers, per metric",
    "worst_by_orp": "worst case by ORP (every metric at each scene's highest-ORP power)",
    "mean": "mean over the 18 powers",
}


def first_batches(reader: ShardReader, count: int, batch_size: int, graph_fn=None):
    """The first `count` records of `reader` in batches of `batch_size`, in shard order, the last
    batch padded with masked copies or masked beyond `count` (`benchmark.run` drops them)."""
    size = max(1, min(batch_size, count))
    kwargs = {} if graph_fn is None else {"graph_fn": graph_fn}
    batches = epoch_batches(reader, size, shuffle=False, pad_remainder=True, **kwargs)
    for i, batch in enumerate(itertools.islice(batches, -(-count // size))):
        beyond = np.arange(i * size, (i + 1) * size) >= count
        if beyond.any():
            mask = np.asarray(batch.example.mask) & ~beyond
            batch = dataclasses.replace(batch, example=batch.example.replace(mask=mask))
        yield batch


def select_variants(results: benchmark.Results, variants: Sequence[str]) -> benchmark.Results:
    """`results` with each entry's variants restricted to `variants` (for a table's rows)."""
    keep = {e: tuple(v for v in vs if v in variants) for e, vs in results.variants.items()}
    return dataclasses.replace(results, variants=keep)


def paper_tables(results: benchmark.Results, table: str, header: str) -> str:
    """The markdown of the paper's tables: 'main' (Table I on original scenes, Table II on the
    perturbed ones, worst case and mean over the powers), 'ablation' (the appendix's aggregation
    variants on original scenes) or 'all', under a `header` line."""
    if table not in TABLES:
        raise ValueError(f"table {table!r}: expected one of {TABLES}")
    parts = [header]
    main = select_variants(results, MAIN_VARIANTS)
    if table in ("main", "all"):
        parts += [
            "## Table I: original scenes",
            benchmark.markdown(*benchmark.table_original(main)),
        ]
        for reduce, what in REDUCTION_TITLES.items():
            table_ii = benchmark.table_attacks(main, reduce)
            parts += [f"## Table II: perturbed scenes, {what}", benchmark.markdown(*table_ii)]
    if table in ("ablation", "all"):
        parts += [
            "## Appendix table: aggregation variants on original scenes",
            benchmark.markdown(*benchmark.table_original(results)),
        ]
    return "\n\n".join(parts)


def category_tables(
    results: benchmark.Results, mix: dict[str, float] | None = None, mix_name: str = ""
) -> str:
    """The main rows by scene category (original scenes and each attack's worst-case ORP), and
    with `mix` (`breakdown.mix_of`) the same rows reweighted to that scene mix."""
    main = select_variants(results, MAIN_VARIANTS)
    parts = [
        "## By scene category of the TV's ground-truth future (attack ORP: worst case)",
        benchmark.markdown(*breakdown.table_by_category(main)),
    ]
    if mix:
        header, body, coverage = breakdown.table_reweighted(main, mix)
        shares = ", ".join(f"{c} {100 * w:.1f}%" for c, w in mix.items() if w > 0)
        parts += [
            f"## Reweighted to the scene mix of {mix_name} ({shares}; its categories found here: "
            f"{100 * coverage:.1f}% of it; attacks: worst case)",
            benchmark.markdown(header, body),
        ]
    return "\n\n".join(parts)


def write_results(results: benchmark.Results, tables: str, out: str | Path) -> Path:
    """tables.md, results.json and results.csv (one record per entry, variant and setting)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "tables.md").write_text(tables + "\n")
    rows = benchmark.records_of(results)
    (out / "results.json").write_text(json.dumps(rows, indent=2, default=float))
    fields = sorted({k for r in rows for k in r}, key=lambda k: (k not in rows[0], k))
    with (out / "results.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fields)
        writer.writeheader()
        writer.writerows(rows)
    return out


def perturbed_report(
    entries: Sequence[benchmark.Entry],
    reader: ShardReader,
    prior: benchmark.Prior | None,
    count: int,
    *,
    progress: bool = True,
    convention: str = attack.DEFAULT_CONVENTION,
) -> str:
    """Original and scene-attack tables of `entries` (SD ones with GS) on the first `count`
    scenes of `reader`: what a training run prints at its end."""
    count = min(count, len(reader))
    results = benchmark.run(
        entries, first_batches(reader, count, 16), variants=("gs",), prior=prior,
        progress=progress, total=count, convention=convention,
    )  # fmt: skip
    parts = [
        f"\n## {results.num_scenes} val scenes, original (K-hat = 6; SD models with GS)",
        benchmark.markdown(*benchmark.table_original(results)),
    ]
    for reduce in ("worst", "mean"):
        parts += [
            f"\n## Perturbed ({convention} convention), {REDUCTION_TITLES[reduce]}",
            benchmark.markdown(*benchmark.table_attacks(results, reduce)),
        ]
    return "\n".join(parts)
