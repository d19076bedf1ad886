"""Table 3 from four evaluation summaries: gap closed, the small-gap rule, the mean, the file."""

import json

import pytest

from eval.table3 import gap_closed, main, table3, table3_text


def _summary(ads: dict[int, float]) -> dict:
    names = {1: "cup", 4: "fork"}
    return {"objects": {str(k): {"ad": v, "n_gt": 100 + k, "name": names[k]} for k, v in ads.items()}}


SUMS = {
    "teacher": _summary({1: 50.0, 4: 30.0}),
    "lower": _summary({1: 20.0, 4: 10.0}),
    "selfsup": _summary({1: 35.0, 4: 12.0}),
    "upper": _summary({1: 50.0, 4: 13.0}),
}


def test_gap_closed_and_the_small_gap_rule():
    assert gap_closed(20.0, 35.0, 50.0) == pytest.approx(0.5)
    assert gap_closed(10.0, 12.0, 13.0) is None  # a 3-point gap says nothing
    assert gap_closed(10.0, 5.0, 20.0) == pytest.approx(-0.5)  # self-supervision can also hurt


def test_table3_document_and_text():
    doc = table3(SUMS, {"boxes": "gt"})
    cup, fork = doc["objects"]["cup"], doc["objects"]["fork"]
    assert cup == {"obj_id": 1, "n": 101, "teacher": 50.0, "lower": 20.0, "selfsup": 35.0, "upper": 50.0,
                   "gap_closed": pytest.approx(0.5)}  # fmt: skip
    assert fork["gap_closed"] is None
    assert doc["mean"]["lower"] == 15.0 and doc["mean"]["upper"] == 31.5 and doc["mean"]["n"] == 205
    assert doc["mean"]["gap_closed"] == pytest.approx((23.5 - 15.0) / (31.5 - 15.0))
    assert doc["settings"] == {"boxes": "gt"}
    text = table3_text(doc)
    assert "cup" in text and "50 %" in text and "boxes: gt" in text
    with pytest.raises(ValueError, match="upper"):
        table3({k: v for k, v in SUMS.items() if k != "upper"})


def test_main_writes_table3_json(tmp_path, capsys):
    args = []
    for k, v in SUMS.items():
        (tmp_path / f"{k}.json").write_text(json.dumps(v))
        args += [f"--{k}", str(tmp_path / f"{k}.json")]
    assert main(args + ["--out", str(tmp_path / "t3.json"), "--setting", "detections=detect"]) == 0
    doc = json.loads((tmp_path / "t3.json").read_text())
    assert (
        doc["objects"]["cup"]["gap_closed"] == pytest.approx(0.5)
        and doc["settings"]["detections"] == "detect"
    )
    (tmp_path / "upper.json").write_text("{not json")
    assert main(args + ["--out", str(tmp_path / "t4.json")]) == 2
    assert "upper.json" in capsys.readouterr().err and not (tmp_path / "t4.json").exists()


def test_ablation_rows_are_scored_against_the_same_bounds(tmp_path, capsys):
    no_physics = _summary({1: 26.0, 4: 11.0})
    doc = table3(SUMS, {}, {"no_physics": no_physics})
    row = doc["ablations"]["no_physics"]
    assert row["cup"] == {"selfsup": 26.0, "gap_closed": pytest.approx(0.2)}  # (26 - 20) / (50 - 20)
    assert row["fork"]["gap_closed"] is None  # its 3-point gap again
    assert row["mean"]["selfsup"] == 18.5
    assert row["mean"]["gap_closed"] == pytest.approx((18.5 - 15.0) / (31.5 - 15.0))
    assert "ablations" not in table3(SUMS)  # the four-row document is unchanged without them
    assert "no_physics (closed)" in table3_text(doc) and "26.0 (20 %)" in table3_text(doc)
    with pytest.raises(ValueError, match="ablation no_physics summary has no object 4"):
        table3(SUMS, {}, {"no_physics": _summary({1: 26.0})})
    args = []
    for k, v in {**SUMS, "no_physics": no_physics}.items():
        (tmp_path / f"{k}.json").write_text(json.dumps(v))
        args += [f"--{k}", str(tmp_path / f"{k}.json")] if k in SUMS else []
    out = tmp_path / "t3.json"
    assert main(args + ["--out", str(out), "--ablation", f"no_physics={tmp_path / 'no_physics.json'}"]) == 0
    assert json.loads(out.read_text())["ablations"]["no_physics"]["cup"]["selfsup"] == 26.0
    assert main(args + ["--out", str(tmp_path / "t5.json"), "--ablation", "lower=x.json"]) == 2
    assert "new ROW" in capsys.readouterr().err and not (tmp_path / "t5.json").exists()
