"""Paper-style text tables of an evaluation summary (the JSON document of ``eval.evaluate.summarise``)."""

from __future__ import annotations

import math


def _fmt(x, digits: int = 1) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{digits}f}"


def _render(header: list[str], rows: list[list[str]], footer: bool) -> str:
    """Aligned columns; with ``footer`` the last row (the mean) is set off by a rule."""
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]

    def line(cells):
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    rule = "-" * len(line(header))
    body = [line(r) for r in rows]
    if footer and body:
        body.insert(len(body) - 1, rule)
    return "\n".join([line(header), rule, *body])


def pose_table(summary: dict, threshold: float = 0.1) -> str:
    """Per-object recall table: ADD, ADD-S, ADD(-S) (percent at ``threshold`` x diameter), ADD(-S) with
    the GT translation substituted (``gt-t``: the rotation alone), AUC of ADD(-S), mean and median
    rotation / translation error; last row the mean over objects. ``*`` marks objects scored with ADD-S
    in the ADD(-S) columns."""
    pct = f"{threshold:g}d"
    header = [
        "object",
        "n_gt",
        f"ADD<{pct}",
        f"ADD-S<{pct}",
        f"ADD(-S)<{pct}",
        f"gt-t ADD(-S)<{pct}",
        "AUC ADD(-S)",
        "re deg",
        "re med",
        "te mm",
        "te med",
    ]

    def cells(label: str, r: dict) -> list[str]:
        return [
            label,
            str(r["n_gt"]),
            _fmt(r["add"]),
            _fmt(r["adds"]),
            _fmt(r["ad"]),
            _fmt(r.get("ad_gt_t")),
            _fmt(r["auc_ad"]),
            _fmt(r["re_deg_mean"], 2),
            _fmt(r.get("re_deg_median"), 2),
            _fmt(r["te_mm_mean"], 2),
            _fmt(r.get("te_mm_median"), 2),
        ]

    rows = []
    for obj_id, r in summary["objects"].items():
        name = r.get("name", obj_id)
        label = f"{name}{'*' if r.get('symmetric') else ''}" + ("" if name == obj_id else f" ({obj_id})")
        rows.append(cells(label, r))
    m = summary.get("mean") or {}
    if m:
        rows.append(cells("mean", m))
    return _render(header, rows, footer=bool(m))


def normals_table(summary: dict) -> str:
    """Per-object normal-angle table (PPP-Net's columns): mean, median (deg), % below 11.25 / 22.5 / 30
    degrees, mask IoU; objects without ``normals`` are left out."""
    header = ["object", "n_roi", "mean deg", "median deg", "<11.25", "<22.5", "<30", "mask IoU"]
    rows = []
    items = [(k, r) for k, r in summary["objects"].items() if "normals" in r]
    if "normals" in (summary.get("mean") or {}):
        items.append(("mean", {"name": "mean", "normals": summary["mean"]["normals"]}))
    for obj_id, r in items:
        n = r["normals"]
        name = r.get("name", obj_id)
        rows.append(
            [
                name if name == obj_id else f"{name} ({obj_id})",
                str(n["n_roi"]),
                _fmt(n["mean"], 2),
                _fmt(n["median"], 2),
                _fmt(n["pct_11_25"]),
                _fmt(n["pct_22_5"]),
                _fmt(n["pct_30"]),
                _fmt(n["mask_iou_mean"], 3),
            ]
        )
    return _render(header, rows, footer="normals" in (summary.get("mean") or {})) if rows else ""
