"""The paper's Table 3 (self-supervision) from four ``polar6d evaluate --json`` summaries of one test split:
the teacher, the student before fine-tuning (``lower``: trained on synthetic data only), after S2P3
self-supervision (``selfsup``) and trained further on the target domain's labels (``upper``).

    table3.json = {"objects": {"<name>": {"obj_id", "n", "teacher", "lower", "selfsup", "upper",
                   "gap_closed"}}, "mean": {...}, "settings": {...}
                   [, "ablations": {"<row>": {"<name>" | "mean": {"selfsup", "gap_closed"}}}]}

ADD(-S) recall in percent; ``gap_closed`` = (selfsup - lower) / (upper - lower), null where the gap
upper - lower is under ``MIN_GAP`` points (too small to say what closed it). Ablation rows (a
fine-tuning run with one term switched off, e.g. ``no_physics``) are self-supervised rows of their own,
scored against the same lower and upper bounds.

    python -m eval.table3 --teacher T.json --lower L.json --selfsup S.json --upper U.json
        --out table3.json [--setting KEY=VALUE ...] [--ablation ROW=EVAL.json ...]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from datagen.layout import atomic_write_bytes

from .tables import _fmt, _render

ROWS = ("teacher", "lower", "selfsup", "upper")
MIN_GAP = 5.0  # ADD(-S) points


def gap_closed(lower: float, selfsup: float, upper: float) -> float | None:
    """(selfsup - lower) / (upper - lower); None where upper - lower < MIN_GAP."""
    gap = upper - lower
    return None if gap < MIN_GAP else (selfsup - lower) / gap


def table3(
    summaries: dict[str, dict], settings: dict | None = None, ablations: dict[str, dict] | None = None
) -> dict:
    """The Table 3 document from the four evaluation summaries (keys ``ROWS``), each the JSON of
    ``polar6d evaluate`` on the same split and objects, and from the summaries of ablation runs
    (``{row: summary}``, optional)."""
    missing = [r for r in ROWS if r not in summaries]
    if missing:
        raise ValueError(f"table3: summaries of {missing} missing")
    ref = summaries["lower"]["objects"]
    objects = {}
    for key, o in sorted(ref.items(), key=lambda kv: int(kv[0])):
        row = {"obj_id": int(key), "n": int(o["n_gt"])}
        for r in ROWS:
            row[r] = _ad(summaries[r], key, r)
        row["gap_closed"] = gap_closed(row["lower"], row["selfsup"], row["upper"])
        objects[o.get("name", key)] = row
    mean = {r: sum(v[r] for v in objects.values()) / len(objects) for r in ROWS}
    mean["gap_closed"] = gap_closed(mean["lower"], mean["selfsup"], mean["upper"])
    mean["n"] = sum(v["n"] for v in objects.values())
    doc = {"objects": objects, "mean": mean, "settings": dict(settings or {})}
    if ablations:
        doc["ablations"] = {}
        for name, summary in ablations.items():
            rows = {}
            for obj, v in objects.items():
                ad = _ad(summary, str(v["obj_id"]), f"ablation {name}")
                rows[obj] = {"selfsup": ad, "gap_closed": gap_closed(v["lower"], ad, v["upper"])}
            ad = sum(r["selfsup"] for r in rows.values()) / len(rows)
            rows["mean"] = {"selfsup": ad, "gap_closed": gap_closed(mean["lower"], ad, mean["upper"])}
            doc["ablations"][name] = rows
    return doc


def _ad(summary: dict, key: str, row: str) -> float:
    got = summary["objects"].get(key)
    if got is None:
        raise ValueError(f"table3: the {row} summary has no object {key}")
    return float(got["ad"])


def table3_text(doc: dict) -> str:
    """Table 3 as the paper lays it out: one row per object, teacher | student lower bound | S2P3
    self-supervised | upper bound | gap closed, then the mean."""
    header = ["object", "n", "teacher", "lower", "self-sup.", "upper", "gap closed"]

    def cells(name, v):
        return [name, str(v["n"]), *(_fmt(v[r]) for r in ROWS), _closed(v)]

    rows = [cells(name, v) for name, v in doc["objects"].items()] + [cells("mean", doc["mean"])]
    text = (
        "ADD(-S) recall (%), "
        + ", ".join(f"{k}: {v}" for k, v in doc["settings"].items())
        + "\n"
        + _render(header, rows, footer=True)
    )
    if doc.get("ablations"):
        names = list(doc["ablations"])
        header = ["object", "self-sup.", *(f"{n} (closed)" for n in names)]
        rows = []
        for obj in [*doc["objects"], "mean"]:
            full = doc["mean"] if obj == "mean" else doc["objects"][obj]
            abl = [doc["ablations"][n][obj] for n in names]
            rows.append([obj, _fmt(full["selfsup"]), *(f"{_fmt(a['selfsup'])} ({_closed(a)})" for a in abl)])
        text += "\nablations: ADD(-S) recall (%) of fine-tuning with one term off (gap closed)\n"
        text += _render(header, rows, footer=True)
    return text


def _closed(row: dict) -> str:
    return "-" if row["gap_closed"] is None else f"{100 * row['gap_closed']:.0f} %"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for r in ROWS:
        ap.add_argument(f"--{r}", required=True, type=Path, help=f"evaluate --json summary of the {r}")
    ap.add_argument("--out", required=True, type=Path, help="table3.json to write")
    ap.add_argument("--setting", action="append", default=[], metavar="KEY=VALUE", help="recorded setting")
    ap.add_argument(
        "--ablation", action="append", default=[], metavar="ROW=EVAL.json",
        help="evaluate --json summary of an ablation run (fine-tuning with one term off), e.g. no_physics=…",
    )  # fmt: skip
    a = ap.parse_args(argv)
    paths = {r: getattr(a, r) for r in ROWS}
    for spec in a.ablation:
        name, sep, path = spec.partition("=")
        if not (sep and name and path) or name in paths:
            print(
                f"table3: error: --ablation {spec!r}: expected ROW=EVAL.json with a new ROW", file=sys.stderr
            )
            return 2
        paths[name] = Path(path)
    summaries = {}
    for r, path in paths.items():
        try:
            summaries[r] = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            print(f"table3: error: {path}: {e}", file=sys.stderr)
            return 2
    settings = dict(s.split("=", 1) for s in a.setting if "=" in s)
    ablations = {r: v for r, v in summaries.items() if r not in ROWS}
    try:
        doc = table3({r: summaries[r] for r in ROWS}, settings, ablations)
    except (ValueError, KeyError) as e:
        print(f"table3: error: {e}", file=sys.stderr)
        return 2
    atomic_write_bytes(a.out, (json.dumps(doc, indent=2) + "\n").encode())
    print(table3_text(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
