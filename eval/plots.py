"""Plots of evaluation results and training logs (matplotlib's object API with the Agg canvas; pyplot is
never imported, so nothing opens a window or needs a display). Every PNG is written atomically."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from datagen.layout import atomic_write_with


def _figure(n_panels: int, panel_w: float = 4.0, panel_h: float = 3.0, max_cols: int = 3):
    from matplotlib.figure import Figure

    cols = max(1, min(max_cols, n_panels))
    rows = max(1, math.ceil(n_panels / cols))
    fig = Figure(figsize=(panel_w * cols, panel_h * rows), layout="constrained")
    axes = [fig.add_subplot(rows, cols, k + 1) for k in range(n_panels)]
    return fig, axes


def _save(fig, out_png: str | Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    out_png = Path(out_png)
    atomic_write_with(out_png, lambda tmp: fig.savefig(tmp, format="png", dpi=100), suffix=".png")
    return out_png


def plot_error_histograms(
    errors_by_object: dict[str, dict[str, np.ndarray]], out_png: str | Path, threshold_by_object=None
) -> Path:
    """One panel per object with histograms of its per-instance errors.

    ``errors_by_object``: {label: {"ADD(-S) / d": errors, ...}}; infinite errors (no estimate) are
    counted in the legend, not drawn. ``threshold_by_object`` {label: x} draws the recall threshold.

    Shape: each errors array (N,).
    """
    labels = list(errors_by_object)
    fig, axes = _figure(max(1, len(labels)))
    for ax, label in zip(axes, labels):
        for name, errs in errors_by_object[label].items():
            e = np.asarray(errs, dtype=np.float64)
            finite = e[np.isfinite(e)]
            missing = e.size - finite.size
            ax.hist(finite, bins=30, alpha=0.6, label=f"{name} (n={finite.size}, no est./inf: {missing})")
        if threshold_by_object and label in threshold_by_object:
            ax.axvline(threshold_by_object[label], color="k", linestyle="--", linewidth=1, label="threshold")
        ax.set_title(str(label))
        ax.set_xlabel(" / ".join(errors_by_object[label]) or "error")
        ax.set_ylabel("instances")
        ax.legend(fontsize=7)
    return _save(fig, out_png)


def plot_recall_bars(summary: dict, out_png: str | Path, keys=("add", "adds", "ad")) -> Path:
    """Grouped bars of per-object recall (percent) for ``keys`` of the summary, plus the mean."""
    names = {"add": "ADD", "adds": "ADD-S", "ad": "ADD(-S)", "auc_ad": "AUC ADD(-S)"}
    objs = list(summary["objects"].items())
    labels = [r.get("name", k) for k, r in objs] + (["mean"] if summary.get("mean") else [])
    rows = [r for _, r in objs] + ([summary["mean"]] if summary.get("mean") else [])
    fig, (ax,) = _figure(1, panel_w=max(4.0, 1.2 * len(labels) + 2), panel_h=3.5)
    x = np.arange(len(labels))
    width = 0.8 / max(1, len(keys))
    for j, k in enumerate(keys):
        vals = [float(r.get(k, float("nan"))) for r in rows]
        ax.bar(x + (j - (len(keys) - 1) / 2) * width, vals, width, label=names.get(k, k))
    ax.set_xticks(x, labels, rotation=30, ha="right")
    ax.set_ylim(0, 100)
    ax.set_ylabel("recall (%)")
    ax.legend(fontsize=8)
    return _save(fig, out_png)


def read_jsonl_metrics(jsonl_path: str | Path) -> list[dict]:
    """Lines of a JSONL metrics log (blank lines skipped); raises ValueError naming file:line."""
    path = Path(jsonl_path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: metrics log not found")
    out = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}:{n}: not valid JSON ({e.msg})") from None
        if not isinstance(rec, dict):
            raise ValueError(f"{path}:{n}: expected a JSON object, got {type(rec).__name__}")
        out.append(rec)
    return out


def plot_training_curves(jsonl_path: str | Path, out_png: str | Path, x_key: str = "step") -> Path:
    """One panel per numeric metric of a JSONL log (lines like {"step": int, "epoch": float, "loss": ...,
    "<name>": ...}) against ``x_key``; metrics logged only on some lines (validation) are drawn with
    markers. Keys whose name contains "loss" use a log y-axis when all values are positive."""
    records = read_jsonl_metrics(jsonl_path)
    if not records:
        raise ValueError(f"{jsonl_path}: no records")
    series: dict[str, tuple[list, list]] = {}
    for k, rec in enumerate(records):
        x = rec.get(x_key, k)
        if not isinstance(x, (int, float)) or isinstance(x, bool):
            raise ValueError(f"{jsonl_path}: record {k + 1}: '{x_key}' must be a number, got {x!r}")
        for name, v in rec.items():
            if name in (x_key, "epoch", "step") or isinstance(v, bool) or not isinstance(v, (int, float)):
                continue
            xs, ys = series.setdefault(name, ([], []))
            xs.append(x)
            ys.append(float(v))
    if not series:
        raise ValueError(f"{jsonl_path}: no numeric metrics besides '{x_key}'")
    fig, axes = _figure(len(series))
    for ax, (name, (xs, ys)) in zip(axes, series.items()):
        sparse = len(xs) < 0.5 * len(records)
        ax.plot(xs, ys, marker="o" if sparse else None, markersize=3, linewidth=1)
        y = np.asarray(ys)
        if "loss" in name and np.all(y[np.isfinite(y)] > 0) and np.any(np.isfinite(y)):
            ax.set_yscale("log")
        ax.set_title(name)
        ax.set_xlabel(x_key)
        ax.grid(True, alpha=0.3)
    return _save(fig, out_png)
