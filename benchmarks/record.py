"""The benchmarks' one record: ``docs/benchmarks.json``, a list of rows keyed by ``protocol`` and
``system``. Each benchmark run with ``--record`` replaces its own rows (same protocol and system)
and keeps every other; each row carries the date it was measured, the command and the versions.
The README's performance table and docs/benchmarks.md are read from it (tests/test_architecture.py
checks the README's figures against it)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from vocabtree.config import IndexConfig, default
from vocabtree.versions import versions

SUITE = Path(__file__).resolve().parents[1] / "docs" / "benchmarks.json"
#: The accuracy protocols of benchmarks/run.py and the figures each one's table shows.
METRICS = {"ukb56+d": ["ns_score", "map", "recall@1"],
           "corridor": ["recall@1", "recall@5", "recall@10", "pr_auc", "recall@100%precision"],
           "landmarks+d": ["map", "recall@1", "recall@5"]}
TIMES = ["train_s", "add_ms", "query_ms", "feat_ms"]
BEAM = default(IndexConfig, "beam")
PROTOCOL_NOTE = (
    "Protocols (see ../shared/data/README.md): **ukb56+d**: the 56 UKBench images (Nistér & "
    "Stewénius 2006) plus 37 distractors, vocabulary trained on them, every UKBench image queries, "
    "N-S = mean of the query's group in the top 4. **corridor** (Milford 2013): database ref/, "
    "queries query/, recall@N against ground_truth.json; PR over the top-1 scores. add_ms is per "
    "database image, query_ms per query without feature extraction (but with word assignment), "
    "feat_ms per image. **landmarks+d**: the real photos of landmarks/ (groups in gt.json) with "
    "ukb56 and the distractors as clutter; every landmark image queries, its group mates are "
    "relevant, itself is junk. Every system's figures are means over the seeds listed (each seeds "
    "its k-means); per-seed figures are in the JSON. Only the row \"vocabtree, verified\" "
    "verifies geometrically (its default query); the peers have no verification.")


def stamped(row: dict, command: str | None = None) -> dict:
    """``row`` with the date, the command that measured it and the versions it ran with."""
    line = command or "python " + " ".join(["benchmarks/" + Path(sys.argv[0]).name, *canonical(sys.argv[1:])])
    return {**row, "measured": time.strftime("%Y-%m-%d"), "command": line, "versions": versions()}


def publish(figures: object, json_path: str | None, rows: list[dict] | None) -> None:
    """Print a benchmark's figures as JSON, write them to ``json_path`` when given, and record
    ``rows`` (already stamped) when given (``--record``)."""
    text = json.dumps(figures, indent=1)
    print(text)
    if json_path:
        Path(json_path).write_text(text + "\n")
    if rows:
        record(rows)


def per_seed(runs: list[dict], keys: tuple[str, ...]) -> dict[str, list]:
    """Each of ``keys`` over the runs of the seeds, in order."""
    return {k: [r[k] for r in runs] for k in keys}


def canonical(argv: list[str]) -> list[str]:
    """A benchmark's arguments without those that only say where its output goes (``--record``,
    ``--json [FILE]``, ``--out DIR``)."""
    out: list[str] = []
    for k, a in enumerate(argv):
        value_of = k > 0 and argv[k - 1] in ("--json", "--out") and not a.startswith("-")
        if a not in ("--record", "--json", "--out") and not value_of:
            out.append(a)
    return out


def record(rows: list[dict], path: Path = SUITE) -> None:
    """Write ``rows`` into the suite's record, replacing the rows of the same protocol and system."""
    keys = {(r["protocol"], r.get("system")) for r in rows}
    kept = json.loads(path.read_text()) if path.exists() else []
    merged = [r for r in kept if (r["protocol"], r.get("system")) not in keys] + rows
    path.write_text(json.dumps(merged, indent=1) + "\n")
    path.with_suffix(".md").write_text(render(merged))
    print(f"recorded {len(rows)} rows in {path} (and its .md)", file=sys.stderr)


def fmt(v: object) -> str:
    """A table cell: floats to 3 decimals (whole numbers from 100 up), None as a dash."""
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 100 else f"{v:.0f}"
    return str(v)


def render(rows: list[dict]) -> str:
    """docs/benchmarks.md: the accuracy protocols' tables with the peers, the vocabulary and scale
    figures, then every other benchmark's rows, each with its date and command."""
    lines = ["# Benchmarks", "",
             "Every figure here and in the README's performance table is a row of `docs/benchmarks.json`, "
             "written by the benchmark named in its row (`--record`), with the date it was measured, "
             "the command and the versions. Same machine and data for every system; the machine has 2 "
             "cores and is shared, so timings are ±20 % (ratios are against a reference timed in the "
             "same run).", ""]
    for name, metrics in METRICS.items():
        cols = metrics + TIMES
        lines += [f"## {name}", "", "| system | " + " | ".join(cols) + " | measured | settings |",
                  "|" + " --- |" * (len(cols) + 3)]
        for r in (r for r in rows if r["protocol"] == name):
            if "status" in r:
                lines.append(f"| {r['system']} | {r['status']} |" + " |" * (len(cols) + 1))
                continue
            s = ", ".join(f"{k}={v}" for k, v in r["settings"].items())
            lines.append(f"| {r['system']} | " + " | ".join(fmt(r.get(c)) for c in cols)
                         + f" | {r.get('measured', '–')} | {s} |")
        lines.append("")
    lines += [PROTOCOL_NOTE, ""]
    for r in rows:
        if r["protocol"] == "vocabulary":
            lines += ["## Vocabulary", "", "| figure | value |", "| --- | --- |",
                      f"| train 10×6 on {r['descriptors']:,} SIFT-like descriptors | {r['train_s']:.1f} s |",
                      f"| quantise 1,000 descriptors (10×6), greedy / beam {BEAM} (database default) | "
                      f"{r['quantize_1000_ms_median']:.2f} / "
                      f"{r[f'quantize_1000_ms_median_beam{BEAM}']:.2f} ms |",
                      f"| quantise 1,000 real SIFT descriptors (10×6 tree on {r['real_descriptors']:,} real "
                      f"ones), greedy / beam {BEAM} | {r['real_quantize_1000_ms_median']:.2f} / "
                      f"{r[f'real_quantize_1000_ms_median_beam{BEAM}']:.2f} ms |", ""]
        elif r["protocol"] == "scale":
            lines += ["## Inverted file at scale", "",
                      f"{r['images']:,} images × {r['words_per_image']:,} Zipf(1) words over "
                      f"{r['vocabulary']:,}; {r['postings']:,} postings, "
                      f"{r['postings_touched_median']:,.0f} touched per exact query.", "",
                      "| figure | value |", "| --- | --- |"]
            lines += [f"| `{k}` | {r[k]} |" for k in ("query_ms_median", "scipy_sparse_ms_median",
                      "query_ms_median_stoplist", "bytes_per_posting", "open_s", "build_s")] + [""]
    others = [r for r in rows if r["protocol"] not in (*METRICS, "vocabulary", "scale")]
    for name in dict.fromkeys(r["protocol"] for r in others):
        lines += [f"## {name}", "", "| system | figures | measured | command |", "| --- | --- | --- | --- |"]
        for r in (r for r in others if r["protocol"] == name):
            figures = ", ".join(f"{k} {fmt(v)}" for k, v in r.items() if isinstance(v, int | float)
                                and not isinstance(v, bool))
            lines.append(f"| {r.get('system', '–')} | {figures} | {r.get('measured', '–')} | "
                         f"`{r.get('command', '–')}` |")
        lines.append("")
    lines += ["See docs/tuning.md for what moved the accuracy figures.", ""]
    return "\n".join(lines)
