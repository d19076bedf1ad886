"""The paper's Tables 1-3 from polar6d run folders, ours beside the published numbers, in two modes.

    python benchmarks/paper_tables.py --table1 RGB POLRGB POLRGB_N OURS [--table3 DIR/table3.json]
        [--detector CKPT] [--work WORK] [--mode both|ppp|strict] [--device cpu|cuda] [--json OUT]
    python benchmarks/paper_tables.py --preset paper [--out runs/paper] > paper.sh   # GPU plan

``--table1`` takes four ``make teacher-cpu`` folders, in this order (Table 1's rows):
``MODALITY=rgb NORMALS=0``, ``MODALITY=polrgb NORMALS=0``, ``MODALITY=polrgb`` (normals on) and
``MODALITY=polrgb+phyn``; ``--table3`` the ``table3.json`` of a ``make selfsup-cpu OUT=DIR``.
``--table1`` given again (four more folders, e.g. the same rows with ``SEED=1``) adds a seed: Tables 1
and 2 then print the mean over the seeds, and Table 1 ``mean±h`` with h half the range, so the
interval spans every seed's value (for two seeds, both values are mean ± h).

- **Table 1** (modalities): cup and fork, ADD (``add``) and the normal angles (mean, median, % of
  pixels below 11.25 / 22.5 / 30 degrees) of the four runs; "-" where the run has no normals output,
  as in the paper.
- **Table 2** (RGB split): ADD(-S) (``ad``) per object of the ``rgb`` run (the RGB-only baseline,
  the paper's GDR-Net column) and of the ``polrgb+phyn`` run (ours).
- **Table 3** (self-supervision, cup / fork / knife / bottle and their mean): the student lower
  bound, the teacher (the paper's lower-bound teacher), the S2P3 student (the paper's OURS (RGB-Ps))
  and the student upper bound.

Modes, each table labelled with its own:

- **PPP-compatible** (GT boxes): the runs' own ``eval.json`` (``evaluate --min-visib 0.1 --roi``
  on ``predict --gt-boxes``) and ``table3.json`` (``make selfsup-cpu`` predicts with GT boxes): the
  crops come from the ground truth, as PPP-Net's evaluation does.
- **strict** (``--detector CKPT``, a ``polar6d detect`` checkpoint): no ground truth in any input.
  For each Table 1 run: ``detect predict`` on ``DIR/data --split test``, ``predict --detections``
  with ``DIR/run/checkpoints/best.pt``, ``evaluate --min-visib 0.1 --roi``; for Table 3 the same on
  the selfsup folder's ``capture`` test split (``--source raw``) with its teacher and three students,
  assembled by ``eval.table3``. Every GT instance with ``visib_fract >= 0.1`` counts, so an object the
  detector misses is a miss. Files go to ``WORK/<row>/`` (``--work``, default a temporary folder
  removed at the end) with a stamp of their inputs (paths, sizes, mtimes); a rerun with the same
  ``--work`` reuses what matches. Without ``--detector`` the strict tables print as
  "not run (no --detector)". ``make selfsup-cpu`` trained the detector at ``DIR/detector``.

A missing run (no folder, no ``eval.json``, no checkpoint) prints "missing" in its cells and a line
naming the file and the command that makes it; a run whose ``run/config.json`` is not the row's
modality / normals setting is flagged. The paper's numbers are the constants ``PAPER_TABLE1``,
``PAPER_TABLE2`` and ``PAPER_TABLE3`` below, copied from its Tables 1-3 (its real-data test sets; ours
are synthetic renders, so the columns are side by side, not a reproduction claim).

``--preset paper`` prints, as a bash script, what the paper-scale protocol would run on one GPU
machine (it runs nothing itself): ``scenes/paper_six.yaml`` (1000 train + 100 test frames,
612x512, 128 spp) rendered once, the ``paper`` pretrain preset (PPP-Net's ResNet-34 encoders, 256 px
ROI, batch 8, Adam 2e-4, 200 epochs) for the four Table 1 rows, each predicted with GT boxes and
evaluated, the detector, the Table 3 stages of ``make selfsup-cpu`` on ``scenes/capture_like.yaml``
(the student is ``student-cpu`` at the teacher's 256 px ROI: there is no paper-scale student preset),
and last this script in both modes. Expected time on one H100 with 16 CPU cores: about 11-16 hours,
**estimated, not measured** (no GPU run was made for it): rendering about 5-6 h on the CPU cores
(7.7 s per 320x256 32-spp frame on 2 cores, the fresh 575-frame render of scenes/teacher_cpu.yaml,
scaled by 15x the pixel-samples and by 1/8 for 16 cores: about 14 s per frame for the 1100 + 300
frames); each teacher about 1-2 h (200 epochs of
about 5000 crops = 1M crops at an assumed 150-300 crops/s for two ResNet-34 encoders, decoder and
Patch-PnP at batch 8, data loading included), so 4-8 h for the four rows; detector, students,
fine-tuning and the predictions under 1 h. Measure one teacher epoch first and scale.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run as a file from anywhere: the repository's packages first

from eval.tables import _fmt, _render  # noqa: E402

# ----------------------------------------------------------------------------- the paper's numbers
NORMAL_KEYS = ("mean", "median", "pct_11_25", "pct_22_5", "pct_30")
_N = dict.fromkeys(NORMAL_KEYS)  # "-" in the paper: no normals output

# Table 1 (supervised modalities, real test set): rows in TABLE1_ROWS order; ADD in %, angles in deg.
PAPER_TABLE1 = {
    "cup": [
        {**_N, "add": 91.1},
        {**_N, "add": 91.3},
        {"mean": 7.3, "median": 5.5, "pct_11_25": 86.2, "pct_22_5": 96.1, "pct_30": 97.9, "add": 91.3},
        {"mean": 4.5, "median": 3.5, "pct_11_25": 94.7, "pct_22_5": 99.1, "pct_30": 99.6, "add": 97.2},
    ],
    "fork": [
        {**_N, "add": 85.4},
        {**_N, "add": 86.1},
        {"mean": 11.0, "median": 7.3, "pct_11_25": 72.6, "pct_22_5": 90.7, "pct_30": 93.9, "add": 92.9},
        {"mean": 6.5, "median": 4.3, "pct_11_25": 87.6, "pct_22_5": 95.9, "pct_30": 97.6, "add": 95.9},
    ],
}
# Table 2, RGB split: ADD(-S) recall (%) of GDR-Net (RGB only) and of the paper's method.
PAPER_TABLE2 = {
    "cup": {"gdr": 96.7, "ours": 97.2},
    "teapot": {"gdr": 99.0, "ours": 99.9},
    "can": {"gdr": 96.5, "ours": 98.4},
    "fork": {"gdr": 86.6, "ours": 95.9},
    "knife": {"gdr": 92.6, "ours": 96.4},
    "bottle": {"gdr": 94.4, "ours": 97.5},
    "mean": {"gdr": 94.3, "ours": 97.6},
}
# Table 3 (self-supervision, real test set): ADD(-S) recall (%).
TABLE3_OBJECTS = ("cup", "fork", "knife", "bottle")
PAPER_TABLE3 = {
    "lower_student": {"cup": 53.7, "fork": 64.4, "knife": 46.1, "bottle": 47.5, "mean": 52.9},
    "lower_teacher": {"cup": 72.3, "fork": 75.0, "knife": 67.3, "bottle": 76.2, "mean": 72.7},
    "upper_student": {"cup": 86.4, "fork": 88.0, "knife": 91.1, "bottle": 80.4, "mean": 86.5},
    "upper_teacher": {"cup": 91.4, "fork": 91.7, "knife": 90.0, "bottle": 89.4, "mean": 90.6},
    "self6dpp": {"cup": 68.4, "fork": 14.3, "knife": 17.8, "bottle": 33.5, "mean": 34.0},
    "ours_rgb_ps": {"cup": 93.8, "fork": 72.4, "knife": 78.4, "bottle": 78.2, "mean": 80.7},
}
# our table3.json row -> (label, the paper's row)
TABLE3_ROWS = (
    ("lower", "student lower bound", "lower_student"),
    ("teacher", "teacher (lower-bound teacher)", "lower_teacher"),
    ("selfsup", "S2P3 student (OURS RGB-Ps)", "ours_rgb_ps"),
    ("upper", "student upper bound", "upper_student"),
)

# ----------------------------------------------------------------------------- our rows
# (key, modality, normals, input label, outputs label)
TABLE1_ROWS = (
    ("rgb", "rgb", False, "RGB", "NOCS"),
    ("polrgb", "polrgb", False, "PolRGB", "NOCS"),
    ("polrgb_n", "polrgb", True, "PolRGB", "N+NOCS"),
    ("polrgb_phyn_n", "polrgb+phyn", True, "PolRGB+PhyN", "N+NOCS"),
)
TABLE1_OBJECTS = ("cup", "fork")
TABLE2_OBJECTS = ("cup", "teapot", "can", "fork", "knife", "bottle")
PPP = "PPP-compatible: GT boxes"
STRICT = "strict: boxes from polar6d detect, no ground truth in any input"
MISSING = "missing"
COLUMN_NAMES = {
    "mean": "mean",
    "median": "median",
    "pct_11_25": "<11.25",
    "pct_22_5": "<22.5",
    "pct_30": "<30",
    "add": "ADD",
}


class RunError(Exception):
    """A polar6d subprocess of strict mode failed."""


def make_command(key: str, modality: str, normals: bool) -> str:
    return f"make teacher-cpu OUT=DIR MODALITY={modality} NORMALS={int(normals)}  (row {key})"


def find_object(summary: dict, name: str) -> dict | None:
    """The per-object entry of an ``evaluate --json`` summary by object name (None if absent)."""
    for row in summary.get("objects", {}).values():
        if row.get("name") == name:
            return row
    return None


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def check_run_config(run_dir: Path, modality: str, normals: bool) -> str | None:
    """A warning when ``run_dir/run/config.json`` is not the row's setting (None when it is or is absent)."""
    cfg = _read_json(run_dir / "run" / "config.json")
    if cfg is None:
        return None
    model = cfg.get("model", {})
    got = (model.get("modality"), bool(model.get("use_normals", True)))
    if got != (modality, normals):
        return (
            f"{run_dir}: run/config.json is modality {got[0]} with normals {'on' if got[1] else 'off'}, "
            f"the row wants {modality} with normals {'on' if normals else 'off'}"
        )
    return None


# ----------------------------------------------------------------------------- tables as data
def _seed_mean(values: list) -> dict | None:
    """{"mean", "half_range"} of the seeds' numbers that exist (None when none does); half_range
    (max - min) / 2 is None for a single seed, so "mean ± half_range" spans every seed's value."""
    vals = [v for v in values if v is not None]
    if not vals:
        return None
    half = (max(vals) - min(vals)) / 2 if len(vals) > 1 else None
    return {"mean": sum(vals) / len(vals), "half_range": half}


def _row_cells(seeds: list[dict | None]) -> dict | None:
    """One Table 1 row's cells over the seeds: None when every seed's run is missing, else
    {key: mean} plus "half_range" {key: ...} and "seeds" (the per-seed cells, None = missing)."""
    present = [s for s in seeds if s is not None]
    if not present:
        return None
    keys = (*NORMAL_KEYS, "add")
    stats = {k: _seed_mean([s.get(k) for s in present]) for k in keys}
    ours = {k: (st or {}).get("mean") for k, st in stats.items()}
    return ours | {"half_range": {k: (st or {}).get("half_range") for k, st in stats.items()}, "seeds": seeds}


def table1(groups: list[list[dict | None]]) -> dict:
    """{object: [row per TABLE1_ROWS: {"row", "ours", "paper"}]} from one or more seeds' four runs.

    ``groups[s][r]``: seed s's ``evaluate --json`` summary of row r (None = missing). ``ours`` is the
    mean over the seeds that have the run (``_row_cells``); None = missing in every seed, {} = no
    such object.
    """
    out = {}
    for name in TABLE1_OBJECTS:
        rows = []
        for r, ((key, _mod, normals, *_), paper) in enumerate(zip(TABLE1_ROWS, PAPER_TABLE1[name])):
            seeds = []
            for summaries in groups:
                o = None if summaries[r] is None else find_object(summaries[r], name)
                if o is None:  # None: the run is missing; {}: the run has no such object
                    seeds.append(None if summaries[r] is None else {})
                    continue
                n = o.get("normals") if normals else None
                seeds.append({k: (n or {}).get(k) for k in NORMAL_KEYS} | {"add": o.get("add")})
            rows.append({"row": key, "ours": _row_cells(seeds), "paper": paper})
        out[name] = rows
    return out


def table2(rgb: list[dict | None], ours: list[dict | None]) -> dict:
    """{object: {"rgb", "ours", "paper_gdr", "paper_ours"}} + "mean" over the objects both runs have;
    ``rgb`` / ``ours``: the seeds' summaries of the two runs, averaged over the seeds that have them."""
    out = {}
    for name in TABLE2_OBJECTS:
        cell = {}
        for k, summaries in (("rgb", rgb), ("ours", ours)):
            rows = [find_object(s, name) for s in summaries if s]
            st = _seed_mean([r.get("ad") for r in rows if r is not None])
            cell[k] = None if st is None else st["mean"]
        out[name] = cell | {"paper_gdr": PAPER_TABLE2[name]["gdr"], "paper_ours": PAPER_TABLE2[name]["ours"]}
    mean = {}
    for k in ("rgb", "ours"):
        vals = [v[k] for v in out.values() if v[k] is not None]
        mean[k] = sum(vals) / len(vals) if len(vals) == len(TABLE2_OBJECTS) else None
    out["mean"] = mean | {
        "paper_gdr": PAPER_TABLE2["mean"]["gdr"],
        "paper_ours": PAPER_TABLE2["mean"]["ours"],
    }
    return out


def table3(doc: dict | None) -> dict:
    """{our row: {object: {"ours", "paper"}}} for TABLE3_OBJECTS and their mean; ours None = absent."""
    out = {}
    for row, _label, paper_row in TABLE3_ROWS:
        cells = {}
        for name in TABLE3_OBJECTS:
            o = (doc or {}).get("objects", {}).get(name)
            cells[name] = {"ours": None if o is None else o.get(row), "paper": PAPER_TABLE3[paper_row][name]}
        vals = [c["ours"] for c in cells.values() if c["ours"] is not None]
        mean = sum(vals) / len(vals) if doc is not None and len(vals) == len(TABLE3_OBJECTS) else None
        cells["mean"] = {"ours": mean, "paper": PAPER_TABLE3[paper_row]["mean"]}
        out[row] = cells
    return out


def tables_1_2(groups: list[list[Path]], load) -> tuple[dict, dict, list[str]]:
    """Tables 1 and 2 (Table 2: rows rgb and polrgb+phyn) and the notes, from the seeds' four folders
    each; ``load(seed_index, dirs)`` -> (the four summaries, notes)."""
    summaries, notes = [], []
    for i, dirs in enumerate(groups):
        summ, n = load(i, dirs)
        summaries.append(summ)
        notes += n
    t2 = table2([g[0] for g in summaries], [g[3] for g in summaries])
    return table1(summaries), t2, notes


# ----------------------------------------------------------------------------- text
def _cell(ours: dict | None, key: str) -> str:
    """``mean`` or, over two or more seeds, ``mean±half_range``; "missing" when no seed has the run."""
    if ours is None:
        return MISSING
    half = (ours.get("half_range") or {}).get(key)
    return _fmt(ours.get(key)) + ("" if half is None else f"±{_fmt(half)}")


def table1_text(t1: dict, mode: str) -> str:
    parts = []
    for name, rows in t1.items():
        header = ["input", "outputs"]
        for k in (*NORMAL_KEYS, "add"):
            header += [COLUMN_NAMES[k], "paper"]
        body = []
        for (_key, _m, _n, inp, outs), r in zip(TABLE1_ROWS, rows):
            cells = [inp, outs]
            for k in (*NORMAL_KEYS, "add"):
                cells += [_cell(r["ours"], k), _fmt(r["paper"][k])]
            body.append(cells)
        parts.append(
            f"Table 1 [{mode}] {name}: ADD (%), normal angles (mean / median deg, % of pixels below), "
            "ours | paper\n" + _render(header, body, footer=False)
        )
    return "\n\n".join(parts)


def table2_text(t2: dict, mode: str) -> str:
    header = ["object", "RGB (ours)", "GDR (paper)", "PolRGB+PhyN (ours)", "Ours (paper)"]
    body = [
        [name, _fmt(v["rgb"]), _fmt(v["paper_gdr"]), _fmt(v["ours"]), _fmt(v["paper_ours"])]
        for name, v in t2.items()
    ]
    return f"Table 2 [{mode}]: ADD(-S) recall (%), RGB split: RGB-only vs ours\n" + _render(
        header, body, footer=True
    )


def table3_text(t3: dict, mode: str) -> str:
    header = ["method"]
    for name in (*TABLE3_OBJECTS, "mean"):
        header += [name, "paper"]
    body = []
    for row, label, _paper_row in TABLE3_ROWS:
        cells = [label]
        for name in (*TABLE3_OBJECTS, "mean"):
            cells += [_fmt(t3[row][name]["ours"]), _fmt(t3[row][name]["paper"])]
        body.append(cells)
    return (
        f"Table 3 [{mode}]: ADD(-S) recall (%), self-supervision, ours | paper (mean over the four)\n"
        + _render(header, body, footer=False)
    )


# ----------------------------------------------------------------------------- inputs
def load_table1_runs(dirs: list[Path]) -> tuple[list[dict | None], list[str]]:
    """The four runs' eval.json (None where missing) and the notes about them."""
    summaries, notes = [], []
    for (key, mod, normals, *_), d in zip(TABLE1_ROWS, dirs):
        path = d / "eval.json"
        summ = _read_json(path)
        if summ is None:
            why = "no folder" if not d.is_dir() else ("unreadable" if path.is_file() else "no file")
            notes.append(f"missing: {path} ({why}; {make_command(key, mod, normals).replace('DIR', str(d))})")
        else:
            for name in TABLE1_OBJECTS:
                if find_object(summ, name) is None:
                    notes.append(f"{path}: no object named {name}")
        warn = check_run_config(d, mod, normals)
        if warn:
            notes.append(f"warning: {warn}")
        summaries.append(summ)
    return summaries, notes


class Strict:
    """Strict-mode evaluations: detector boxes, predict --detections, evaluate; cached under ``work``."""

    def __init__(self, detector: Path, work: Path, device: str = "cpu"):
        self.detector, self.work, self.device = detector, work, device

    @staticmethod
    def _stamp(paths: list[Path]) -> list:
        return [[str(p.resolve()), p.stat().st_size, p.stat().st_mtime_ns] for p in paths]

    def _polar6d(self, *args: str) -> None:
        cmd = [sys.executable, "-m", "polar6d", *args, "--no-progress"]
        r = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
        if r.returncode != 0:
            tail = (r.stderr.strip() or r.stdout.strip()).splitlines()[-1:] or ["(no output)"]
            raise RunError(f"{' '.join(cmd[2:])}: exit {r.returncode}: {tail[0]}")

    def detections(self, data: Path, split: str, source: str) -> Path:
        key = hashlib.sha256(f"{data.resolve()}|{split}|{source}".encode()).hexdigest()[:12]
        folder = self.work / f"detections_{key}"
        out, stamp = folder / f"detections_{split}.json", folder / "stamp.json"
        want = {
            "inputs": self._stamp([self.detector, data / "dataset.json"]),
            "split": split,
            "source": source,
        }
        if out.is_file() and _read_json(stamp) == want:
            return out
        folder.mkdir(parents=True, exist_ok=True)
        self._polar6d(
            "detect",
            "predict",
            "--checkpoint",
            str(self.detector),
            "--data",
            str(data),
            "--split",
            split,
            "--source",
            source,
            "--device",
            self.device,
            "--out",
            str(out),
        )
        stamp.write_text(json.dumps(want))
        return out

    def evaluate(self, name: str, ckpt: Path, data: Path, source: str = "pol", roi: bool = True) -> dict:
        """evaluate --json of ``ckpt`` on ``data``'s test split with detector boxes (cached)."""
        for p in (ckpt, data / "dataset.json"):
            if not p.is_file():
                raise FileNotFoundError(f"missing: {p}")
        dets = self.detections(data, "test", source)
        folder = self.work / name
        csv, ev, stamp = folder / "results_test.csv", folder / "eval.json", folder / "stamp.json"
        want = {"inputs": self._stamp([ckpt, dets, data / "dataset.json"]), "source": source, "roi": roi}
        if ev.is_file() and _read_json(stamp) == want:
            return json.loads(ev.read_text())
        folder.mkdir(parents=True, exist_ok=True)
        self._polar6d(
            "predict",
            "--checkpoint",
            str(ckpt),
            "--data",
            str(data),
            "--split",
            "test",
            "--detections",
            str(dets),
            "--source",
            source,
            "--device",
            self.device,
            "--out",
            str(csv),
        )
        self._polar6d(
            "evaluate",
            "--data",
            str(data),
            "--split",
            "test",
            "--results",
            str(csv),
            "--min-visib",
            "0.1",
            *(["--roi"] if roi else []),
            "--json",
            str(ev),
        )
        stamp.write_text(json.dumps(want))
        return json.loads(ev.read_text())


def strict_table1_runs(
    strict: Strict, dirs: list[Path], prefix: str = ""
) -> tuple[list[dict | None], list[str]]:
    """One seed's four rows with detector boxes; ``prefix`` keeps each seed's files apart in WORK."""
    summaries, notes = [], []
    for (key, mod, normals, *_), d in zip(TABLE1_ROWS, dirs):
        try:
            summaries.append(
                strict.evaluate(f"table1_{prefix}{key}", d / "run" / "checkpoints" / "best.pt", d / "data")
            )
        except (FileNotFoundError, RunError) as e:
            summaries.append(None)
            notes.append(f"{e} ({make_command(key, mod, normals).replace('DIR', str(d))})")
    return summaries, notes


def strict_table3(strict: Strict, table3_json: Path) -> tuple[dict | None, list[str]]:
    """Table 3's four models on the selfsup folder's capture test split with detector boxes."""
    from eval.table3 import table3 as table3_doc

    root = table3_json.parent
    settings = (_read_json(table3_json) or {}).get("settings", {})
    teacher = Path(settings.get("teacher") or root / "teacher")
    teacher = teacher if teacher.is_absolute() else REPO / teacher  # make runs from the repository root
    ckpts = {"teacher": teacher / "run" / "checkpoints" / "best.pt"}
    ckpts |= {r: root / f"student_{r}" / "checkpoints" / "best.pt" for r in ("lower", "selfsup", "upper")}
    summaries, notes = {}, []
    for row, ckpt in ckpts.items():
        try:
            summaries[row] = strict.evaluate(f"table3_{row}", ckpt, root / "capture", source="raw", roi=False)
        except (FileNotFoundError, RunError) as e:
            notes.append(f"{e} (make selfsup-cpu OUT={root})")
    if len(summaries) < len(ckpts):
        return None, notes
    return table3_doc(summaries, {"test_boxes": "polar6d-detect"}), notes


def load_table3(path: Path | None) -> tuple[dict | None, list[str]]:
    if path is None:
        return None, ["Table 3: no --table3 given (make selfsup-cpu OUT=DIR writes DIR/table3.json)"]
    doc = _read_json(path)
    if doc is None:
        return None, [f"missing: {path} (make selfsup-cpu OUT={path.parent})"]
    notes = []
    boxes = doc.get("settings", {}).get("test_boxes")
    if boxes not in (None, "gt"):
        notes.append(f"warning: {path}: settings.test_boxes is {boxes!r}, not GT boxes")
    missing = [n for n in TABLE3_OBJECTS if n not in doc.get("objects", {})]
    if missing:
        notes.append(f"{path}: no object named {', '.join(missing)}")
    return doc, notes


# ----------------------------------------------------------------------------- the GPU plan
def paper_plan(out: str = "runs/paper", device: str = "cuda") -> str:
    """The ``--preset paper`` protocol as a bash script (module docstring); runs nothing."""
    sh = [
        "#!/usr/bin/env bash",
        "# paper-scale Tables 1-3 (benchmarks/paper_tables.py --preset paper)",
        "set -euo pipefail",
        f'OUT="{out}"',
        'mkdir -p "$OUT"',
        "# 1. the six objects at PPP-Net's resolution (CPU: about 2 h on 16 cores)",
        'polar6d generate scenes/paper_six.yaml --out "$OUT/data" --workers 16',
    ]
    rows = []
    for key, mod, normals, *_ in TABLE1_ROWS:
        d = f"$OUT/{key}"
        rows.append(d)
        sh += [
            f"# Table 1 row {key}: the paper preset (about 1-2 h each on one GPU)",
            f'mkdir -p "{d}" && ln -sfn ../data "{d}/data"',
            f'polar6d pretrain --data "{d}/data" --out "{d}/run" --preset paper --modality {mod}'
            + ("" if normals else " --no-normals")
            + f" --device {device}",
            f'polar6d predict --checkpoint "{d}/run/checkpoints/best.pt" --data "{d}/data" --split test'
            f' --gt-boxes --device {device} --out "{d}/results_test.csv"',
            f'polar6d evaluate --data "{d}/data" --split test --results "{d}/results_test.csv"'
            f' --min-visib 0.1 --roi --json "{d}/eval.json"',
        ]
    t = '"$OUT/polrgb_phyn_n/run/checkpoints/best.pt"'
    s = "$OUT/selfsup"
    roi = "--set model.input_size=256 --set model.output_size=64"  # the paper teacher's ROI
    sh += [
        "# 2. the 2D detector (strict mode) on the teacher data",
        'polar6d detect train --data "$OUT/data" --out "$OUT/detector" --preset cpu-scratch',
        "# 3. Table 3: make selfsup-cpu's stages at paper scale, the Table 1 'ours' row as teacher",
        f'polar6d generate scenes/capture_like.yaml --out "{s}/capture" --workers 16',
        *(
            f'polar6d detect predict --checkpoint "$OUT/detector/checkpoints/best.pt" --data "{s}/capture"'
            f' --split {sp} --source raw --device {device} --out "{s}/detections_{sp}.json"'
            for sp in ("train", "test")
        ),
        f'polar6d pretrain --preset student-cpu {roi} --data "$OUT/data" --out "{s}/student_lower"'
        f" --device {device}",
        f'polar6d finetune --teacher {t} --student "{s}/student_lower/checkpoints/best.pt"'
        f' --data "{s}/capture" --split train --detections "{s}/detections_train.json" --source raw'
        f' --out "{s}/student_selfsup"',
        f'polar6d pretrain --preset student-cpu {roi} --data "{s}/capture" --source raw'
        f' --init "{s}/student_lower/checkpoints/best.pt" --max-steps 600 --out "{s}/student_upper"'
        f" --device {device}",
    ]
    for m in ("teacher", "lower", "selfsup", "upper"):
        ck = t if m == "teacher" else f'"{s}/student_{m}/checkpoints/best.pt"'
        sh += [
            f'polar6d predict --checkpoint {ck} --data "{s}/capture" --split test --gt-boxes --source raw'
            f' --device {device} --out "{s}/results_{m}.csv"',
            f'polar6d evaluate --data "{s}/capture" --split test --results "{s}/results_{m}.csv"'
            f' --min-visib 0.1 --json "{s}/eval_{m}.json"',
        ]
    sh += [
        f'python -m eval.table3 --teacher "{s}/eval_teacher.json" --lower "{s}/eval_lower.json"'
        f' --selfsup "{s}/eval_selfsup.json" --upper "{s}/eval_upper.json" --out "{s}/table3.json"'
        f' --setting test_boxes=gt --setting source=raw --setting teacher="$OUT/polrgb_phyn_n"',
        "# 4. the tables in both modes",
        "python benchmarks/paper_tables.py --table1 "
        + " ".join(f'"{r}"' for r in rows)
        + f' --table3 "{s}/table3.json" --detector "$OUT/detector/checkpoints/best.pt"'
        f' --work "$OUT/strict" --device {device}',
    ]
    return "\n".join(sh) + "\n"


# ----------------------------------------------------------------------------- main
def build(args, work: Path | None) -> tuple[str, dict]:
    """All tables as text and as data, in the requested modes."""
    texts, data = [], {}
    modes = {"both": ("ppp", "strict"), "ppp": ("ppp",), "strict": ("strict",)}[args.mode]
    groups = args.table1 or []  # one list of the four rows' folders per seed
    if "ppp" in modes:
        doc = {}
        notes: list[str] = []
        if groups:
            doc["table1"], doc["table2"], n1 = tables_1_2(groups, lambda _i, dirs: load_table1_runs(dirs))
            notes += n1
            texts += [table1_text(doc["table1"], PPP), table2_text(doc["table2"], PPP)]
        t3doc, n3 = load_table3(args.table3)
        notes += n3
        if t3doc is not None:
            doc["table3"] = table3(t3doc)
            texts.append(table3_text(doc["table3"], PPP))
        texts += ["\n".join(f"[{PPP}] {n}" for n in notes)] if notes else []
        data["ppp"] = doc | {"notes": notes}
    if "strict" in modes:
        if args.detector is None:
            texts.append(f"Tables 1-3 [{STRICT}]: not run (no --detector)")
            data["strict"] = None
        else:
            strict, doc, notes = Strict(args.detector, work, args.device), {}, []
            if not args.detector.is_file():
                notes.append(
                    f"missing: {args.detector} (polar6d detect train, or make selfsup-cpu's DIR/detector)"
                )
            else:
                if groups:
                    doc["table1"], doc["table2"], n1 = tables_1_2(
                        groups, lambda i, dirs: strict_table1_runs(strict, dirs, "" if i == 0 else f"s{i}_")
                    )
                    notes += n1
                    texts += [table1_text(doc["table1"], STRICT), table2_text(doc["table2"], STRICT)]
                if args.table3 is not None:
                    t3doc, n3 = strict_table3(strict, args.table3)
                    notes += n3
                    doc["table3"] = table3(t3doc)
                    texts.append(table3_text(doc["table3"], STRICT))
            texts += ["\n".join(f"[{STRICT}] {n}" for n in notes)] if notes else []
            data["strict"] = doc | {"notes": notes}
    return "\n\n".join(texts), data


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--table1",
        nargs=4,
        action="append",
        type=Path,
        metavar="DIR",
        help="make teacher-cpu folders: rgb NORMALS=0, polrgb NORMALS=0, polrgb, polrgb+phyn; "
        "give it once per seed (SEED=...) to print the mean and half the range over the seeds",
    )
    ap.add_argument("--table3", type=Path, default=None, help="make selfsup-cpu's DIR/table3.json")
    ap.add_argument("--detector", type=Path, default=None, help="polar6d detect checkpoint (strict mode)")
    ap.add_argument("--work", type=Path, default=None, help="strict mode's cache folder (default: temporary)")
    ap.add_argument("--mode", choices=["both", "ppp", "strict"], default="both")
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu", help="strict mode's predictions")
    ap.add_argument("--json", type=Path, default=None, help="also write the tables' numbers here")
    ap.add_argument("--preset", choices=["paper"], default=None, help="print the GPU plan (runs nothing)")
    ap.add_argument("--out", default="runs/paper", help="--preset paper: the plan's output root")
    a = ap.parse_args(argv)
    if a.preset == "paper":
        print(paper_plan(a.out, "cuda"), end="")
        return 0
    if not a.table1 and a.table3 is None:
        ap.error("give --table1 DIR DIR DIR DIR and/or --table3 FILE (or --preset paper)")
    tmp = None
    work = a.work
    if a.detector is not None and work is None:
        work = tmp = Path(tempfile.mkdtemp(prefix="paper_tables."))
    try:
        text, data = build(a, work)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    print(text)
    if a.json is not None:
        a.json.write_text(json.dumps(data, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
