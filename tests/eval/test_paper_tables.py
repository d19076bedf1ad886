"""benchmarks/paper_tables.py: the paper's Tables 1-3 from synthetic ``evaluate --json`` summaries and a
``table3.json`` written here (tiny dicts in the real formats); no training, no subprocess."""

import importlib.util
import json
from pathlib import Path

import pytest

from polar6d.cli import build_parser

REPO = Path(__file__).resolve().parents[2]
NAMES = ("cup", "teapot", "can", "fork", "knife", "bottle")


def _load():
    spec = importlib.util.spec_from_file_location("paper_tables", REPO / "benchmarks" / "paper_tables.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


pt = _load()


def summary(base: float, normals: bool) -> dict:
    """An ``evaluate --json`` document: object k (1-based) has add = base + k, ad = base + 10 + k, and
    with ``normals`` the normal metrics base / 10 + k (mean), ... ."""
    objects = {}
    for k, name in enumerate(NAMES, 1):
        o = {
            "name": name,
            "symmetric": name == "bottle",
            "diameter_mm": 100.0,
            "n_gt": 20,
            "n_gt_excluded": 1,
            "n_est": 20,
            "n_matched": 19,
            "add": base + k,
            "adds": base + 20 + k,
            "ad": base + 10 + k,
            "ad_gt_t": 50.0,
            "auc_ad": 30.0,
            "re_deg_mean": 40.0,
            "te_mm_mean": 20.0,
            "re_deg_median": 30.0,
            "te_mm_median": 15.0,
        }
        if normals:
            o["normals"] = {
                "n_roi": 19,
                "mean": base / 10 + k,
                "median": base / 10 + k - 0.5,
                "pct_11_25": 30.0 + k,
                "pct_22_5": 60.0 + k,
                "pct_30": 70.0 + k,
                "mask_iou_mean": 0.6,
            }
        objects[str(k)] = o
    return {"objects": objects, "mean": {"n_gt": 120, "ad": base + 13.5}, "settings": {"min_visib": 0.1}}


def teacher_run(root: Path, name: str, base: float, modality: str, normals: bool) -> Path:
    d = root / name
    (d / "run").mkdir(parents=True)
    (d / "eval.json").write_text(json.dumps(summary(base, normals)))
    (d / "run" / "config.json").write_text(
        json.dumps({"model": {"modality": modality, "use_normals": normals}})
    )
    return d


@pytest.fixture
def runs(tmp_path):
    return [
        teacher_run(tmp_path, "rgb", 0.0, "rgb", False),
        teacher_run(tmp_path, "polrgb", 100.0, "polrgb", False),
        teacher_run(tmp_path, "polrgb_n", 200.0, "polrgb", True),
        teacher_run(tmp_path, "ours", 300.0, "polrgb+phyn", True),
    ]


@pytest.fixture
def table3_json(tmp_path):
    objects = {
        name: {
            "obj_id": k,
            "n": 30,
            "teacher": 40.0 + k,
            "lower": 10.0 + k,
            "selfsup": 20.0 + k,
            "upper": 30.0 + k,
            "gap_closed": 0.5,
        }
        for k, name in enumerate(NAMES, 1)
    }
    mean = {"teacher": 43.5, "lower": 13.5, "selfsup": 23.5, "upper": 33.5, "gap_closed": 0.5, "n": 180}
    p = tmp_path / "selfsup" / "table3.json"
    p.parent.mkdir()
    p.write_text(json.dumps({"objects": objects, "mean": mean, "settings": {"test_boxes": "gt"}}))
    return p


def cells(text: str, title: str, label: str) -> list[str]:
    """The cells after ``label`` in the row of the table whose title line starts with ``title``."""
    block = text[text.index(title) :].split("\n\n")[0]
    for line in block.splitlines()[1:]:
        if line.startswith(label + " "):
            return line[len(label) :].split()
    raise AssertionError(f"no row {label!r} in\n{block}")


def run(capsys, argv):
    assert pt.main([str(a) for a in argv]) == 0
    return capsys.readouterr().out


def test_ppp_tables_hold_our_numbers_beside_the_papers(runs, table3_json, capsys):
    out = run(capsys, ["--table1", *runs, "--table3", table3_json, "--mode", "ppp"])
    t1 = "Table 1 [PPP-compatible: GT boxes] cup"
    # ours (PolRGB+PhyN, N+NOCS): cup is object 1 of the base-300 run; paper: 4.5 3.5 94.7 99.1 99.6 97.2
    assert cells(out, t1, "PolRGB+PhyN") == [
        "N+NOCS",
        "31.0",
        "4.5",
        "30.5",
        "3.5",
        "31.0",
        "94.7",
        "61.0",
        "99.1",
        "71.0",
        "99.6",
        "301.0",
        "97.2",
    ]
    # the rows without a normals output print "-" for the angles, ours and the paper's
    assert cells(out, t1, "RGB") == ["NOCS", *["-"] * 10, "1.0", "91.1"]
    fork = "Table 1 [PPP-compatible: GT boxes] fork"
    assert cells(out, fork, "PolRGB")[:4] == ["NOCS", "-", "-", "-"]
    assert cells(out, fork, "PolRGB")[-2:] == ["104.0", "86.1"]  # fork = object 4, base 100
    t2 = "Table 2 [PPP-compatible: GT boxes]"
    assert cells(out, t2, "knife") == ["15.0", "92.6", "315.0", "96.4"]  # ad = base + 10 + 5
    assert cells(out, t2, "mean") == ["13.5", "94.3", "313.5", "97.6"]
    t3 = "Table 3 [PPP-compatible: GT boxes]"
    # cup 1, fork 4, knife 5, bottle 6: the mean over the four (4.0 + 10) is ours, not table3.json's six
    assert cells(out, t3, "S2P3 student (OURS RGB-Ps)") == [
        "21.0",
        "93.8",
        "24.0",
        "72.4",
        "25.0",
        "78.4",
        "26.0",
        "78.2",
        "24.0",
        "80.7",
    ]
    assert cells(out, t3, "student lower bound")[:2] == ["11.0", "53.7"]
    assert cells(out, t3, "student upper bound")[-2:] == ["34.0", "86.5"]
    assert cells(out, t3, "teacher (lower-bound teacher)")[-2:] == ["44.0", "72.7"]
    assert "strict" not in out


def test_two_seeds_print_the_mean_and_half_the_range(runs, tmp_path, capsys):
    """A second --table1 (the rows' SEED=1 runs, here base + 4): each cell is the seeds' mean ± half
    their range, so both seeds' values lie at the interval's ends; Table 2 prints the means."""
    seed1 = [
        teacher_run(tmp_path / "s1", d.name, base + 4.0, mod, normals)
        for d, base, mod, normals in zip(
            runs, (0.0, 100.0, 200.0, 300.0), ("rgb", "polrgb", "polrgb", "polrgb+phyn"), (0, 0, 1, 1)
        )
    ]
    out = run(capsys, ["--table1", *runs, "--table1", *seed1, "--mode", "ppp", "--json", tmp_path / "t.json"])
    t1 = "Table 1 [PPP-compatible: GT boxes] cup"
    # cup add: 301 and 305 -> 303 ± 2; normal mean 31.0 and 31.4 -> 31.2 ± 0.2; paper 97.2 unchanged
    row = cells(out, t1, "PolRGB+PhyN")
    assert row[1:3] == ["31.2±0.2", "4.5"] and row[-2:] == ["303.0±2.0", "97.2"]
    assert cells(out, t1, "RGB")[-2:] == ["3.0±2.0", "91.1"]
    assert cells(out, "Table 2 [PPP-compatible: GT boxes]", "knife") == ["17.0", "92.6", "317.0", "96.4"]
    doc = json.loads((tmp_path / "t.json").read_text())["ppp"]["table1"]["fork"][0]["ours"]
    assert doc["add"] == 6.0 and doc["half_range"]["add"] == 2.0
    assert [s["add"] for s in doc["seeds"]] == [4.0, 8.0]


def test_strict_without_detector_says_not_run(runs, table3_json, capsys):
    out = run(capsys, ["--table1", *runs, "--table3", table3_json])
    assert f"Tables 1-3 [{pt.STRICT}]: not run (no --detector)" in out
    assert "Table 1 [PPP-compatible: GT boxes] cup" in out  # --mode both: PPP-compatible still printed


def test_missing_runs_and_mismatched_configs_are_reported(runs, tmp_path, capsys):
    absent = tmp_path / "never_ran"
    (runs[0] / "run" / "config.json").write_text(
        json.dumps({"model": {"modality": "polrgb", "use_normals": True}})
    )
    out = run(capsys, ["--table1", runs[0], absent, runs[2], runs[3], "--mode", "ppp"])
    t1 = "Table 1 [PPP-compatible: GT boxes] cup"
    assert cells(out, t1, "PolRGB")[1:] == ["missing", "-"] * 5 + ["missing", "91.3"]
    assert (
        f"missing: {absent}/eval.json (no folder; make teacher-cpu OUT={absent} MODALITY=polrgb NORMALS=0"
        in out
    )
    assert f"warning: {runs[0]}: run/config.json is modality polrgb with normals on" in out
    assert "Table 3: no --table3 given" in out
    out = run(capsys, ["--table3", tmp_path / "nope" / "table3.json", "--mode", "ppp"])
    assert f"missing: {tmp_path / 'nope' / 'table3.json'} (make selfsup-cpu OUT={tmp_path / 'nope'})" in out


def test_strict_mode_runs_detect_predict_evaluate_and_caches(
    runs, table3_json, tmp_path, capsys, monkeypatch
):
    """Strict mode with the polar6d subprocesses replaced: the commands, detector boxes only, the cache."""
    detector = tmp_path / "detector.pt"
    detector.write_bytes(b"ckpt")
    for d in runs:
        (d / "run" / "checkpoints").mkdir()
        (d / "run" / "checkpoints" / "best.pt").write_bytes(b"t")
        (d / "data").mkdir()
        (d / "data" / "dataset.json").write_text("{}")
    calls = []

    def fake(self, *args):
        build_parser(args[0]).parse_args([*args, "--no-progress"])  # polar6d's own parser takes them
        calls.append(args)
        a = dict(zip(args[::1], args[1::1]))
        if args[0] == "detect":
            Path(a["--out"]).write_text("[]")
        elif args[0] == "predict":
            assert "--detections" in args and "--gt-boxes" not in args
            Path(a["--out"]).write_text("")
        else:
            assert a["--min-visib"] == "0.1" and "--roi" in args
            base = {"table1_rgb": 1000.0}.get(Path(a["--json"]).parent.name, 2000.0)
            Path(a["--json"]).write_text(json.dumps(summary(base, True)))

    monkeypatch.setattr(pt.Strict, "_polar6d", fake)
    work = tmp_path / "work"
    argv = ["--table1", *runs, "--detector", detector, "--work", work, "--mode", "strict"]
    out = run(capsys, argv)
    t2 = "Table 2 [strict: boxes from polar6d detect, no ground truth in any input]"
    assert cells(out, t2, "cup") == ["1011.0", "96.7", "2011.0", "97.2"]
    assert [c[:2] for c in calls].count(("detect", "predict")) == 4 and len(calls) == 12
    assert "PPP-compatible" not in out
    calls.clear()
    assert run(capsys, argv) == out and not calls  # everything reused from --work
    # table3 in strict mode: the selfsup folder's checkpoints are missing -> reported, not run
    out = run(capsys, ["--table3", table3_json, "--detector", detector, "--work", work, "--mode", "strict"])
    root = table3_json.parent
    assert f"missing: {root}/teacher/run/checkpoints/best.pt (make selfsup-cpu OUT={root})" in out
    t3 = "Table 3 [strict: boxes from polar6d detect, no ground truth in any input]"
    assert cells(out, t3, "student lower bound")[:2] == ["-", "53.7"]


def test_paper_preset_prints_the_gpu_plan(capsys, tmp_path):
    out = run(capsys, ["--preset", "paper", "--out", "runs/p"])
    assert out.startswith("#!/usr/bin/env bash") and "set -euo pipefail" in out
    assert "polar6d generate scenes/paper_six.yaml" in out
    assert out.count(" --preset paper --modality ") == 4 and out.count("--no-normals") == 2
    assert "--modality polrgb+phyn" in out and "python -m eval.table3" in out
    assert "benchmarks/paper_tables.py --table1" in out and "--detector" in out


def test_json_output(runs, table3_json, tmp_path, capsys):
    j = tmp_path / "tables.json"
    run(capsys, ["--table1", *runs, "--table3", table3_json, "--json", j])
    doc = json.loads(j.read_text())
    assert doc["strict"] is None
    assert doc["ppp"]["table2"]["cup"] == {"rgb": 11.0, "ours": 311.0, "paper_gdr": 96.7, "paper_ours": 97.2}
    assert doc["ppp"]["table1"]["fork"][3]["paper"]["add"] == 95.9
    assert doc["ppp"]["table3"]["selfsup"]["mean"] == {"ours": 24.0, "paper": 80.7}
