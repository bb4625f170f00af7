"""The report's dataset plots, drawn with matplotlib (Agg) and inlined as SVG text.

Each function takes the rows (hcdata.report.collect) and returns an ``<svg>`` string, or None
when the dataset has nothing to plot (the page says so instead).
"""
from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hcdata.body.body import MISALIGNED_MEDIAN, MISALIGNED_P95  # noqa: E402
from hcdata.classes import CLASS_NAMES, PALETTE  # noqa: E402

# Same rows, same SVG bytes: fixed ids, no timestamp, text kept as text (small, selectable).
_RC = {"svg.hashsalt": "hcdata-report", "svg.fonttype": "none", "font.size": 8}


def _svg(fig) -> str:
    buf = io.StringIO()
    # Fixed margins, not bbox_inches="tight": that draws every figure twice (1.91 s vs 1.17 s measured).
    fig.savefig(buf, format="svg", metadata={"Date": None, "Creator": None})
    plt.close(fig)
    text = buf.getvalue()
    return text[text.index("<svg"):]  # drop the XML prolog and DOCTYPE: inline in HTML


def class_frequency(rows: list[dict]) -> str | None:
    """Share of labelled pixels per class, train vs val (fused labels where a scan has them)."""
    tot = {"train": np.zeros(len(CLASS_NAMES)), "val": np.zeros(len(CLASS_NAMES))}
    for r in rows:
        pix = r.get("fused_pixels") if r.get("fused") else r.get("class_pixels")
        if pix and sum(pix):
            tot["val" if r.get("split") == "val" else "train"] += np.asarray(pix, float)
    if not any(t.sum() for t in tot.values()):
        return None
    with plt.rc_context(_RC):
        fig, ax = plt.subplots(figsize=(7.5, 5.2))
        fig.subplots_adjust(left=0.2, right=0.97, top=0.94, bottom=0.09)
        y = np.arange(len(CLASS_NAMES))
        for k, (name, t) in enumerate(tot.items()):
            share = t / t.sum() if t.sum() else t
            ax.barh(y + (k - 0.5) * 0.4, np.maximum(share, 1e-7), height=0.4, label=f"{name} ({int(t.sum()):,} px)",
                    color=["#3b6ea5", "#e08a2c"][k])
        ax.set_yticks(y, CLASS_NAMES)
        ax.invert_yaxis()
        ax.set_xscale("log")
        ax.set_xlim(1e-5, 1)
        ax.set_xlabel("share of labelled pixels (log)")
        ax.legend(loc="lower right")
        ax.set_title("Class pixel frequency")
        return _svg(fig)


def distance_distribution(rows: list[dict]) -> str | None:
    """Scan-to-body median and p95 over the body size, with the misaligned thresholds."""
    med = [r["s2b_median"] / r["body_size"] for r in rows if r.get("body_size") and r.get("s2b_median") is not None]
    p95 = [r["s2b_p95"] / r["body_size"] for r in rows if r.get("body_size") and r.get("s2b_p95") is not None]
    if not med:
        return None
    with plt.rc_context(_RC):
        fig, axes = plt.subplots(1, 2, figsize=(7.5, 2.6))
        fig.subplots_adjust(left=0.08, right=0.98, top=0.86, bottom=0.19, wspace=0.25)
        for ax, vals, lim, name in ((axes[0], med, MISALIGNED_MEDIAN, "median"), (axes[1], p95, MISALIGNED_P95, "p95")):
            vals = np.asarray(vals) * 100
            hi = max(vals.max(), lim * 100) * 1.1
            ax.hist(vals, bins=np.linspace(0, hi, 31), color="#3b6ea5")
            ax.axvline(lim * 100, color="#c0392b", ls="--", label=f"misaligned above {lim:.1%}")
            ax.set_xlabel(f"scan-to-body {name}, % of body size")
            ax.set_ylabel("scans")
            ax.legend()
        fig.suptitle("Scan-to-body distance")
        return _svg(fig)


def labelled_views(rows: list[dict]) -> str | None:
    """How many views each rendered scan has labelled (labels/), and fused (labels_fused/)."""
    done = [r for r in rows if r["status"] == "rendered"]
    if not done:
        return None
    n = max(r.get("n_views") or 0 for r in done) or 36
    with plt.rc_context(_RC):
        fig, ax = plt.subplots(figsize=(7.5, 2.4))
        fig.subplots_adjust(left=0.08, right=0.98, top=0.88, bottom=0.2)
        bins = np.arange(n + 2) - 0.5
        ax.hist([[len(r.get("labelled") or []) for r in done], [len(r.get("fused") or []) for r in done]],
                bins=bins, label=["labels/", "labels_fused/"], color=["#3b6ea5", "#7fb17f"])
        ax.set_xlabel(f"labelled views (of {n})")
        ax.set_ylabel("scans")
        ax.legend()
        ax.set_title("Labelled views per scan")
        return _svg(fig)


def class_iou(rows: list[dict]) -> str | None:
    """Mean per-class IoU against ground truth over the scans that have scores for it."""
    vals: dict[str, list[float]] = {}
    for r in rows:
        for name, v in (r.get("per_class_iou") or {}).items():
            if name in CLASS_NAMES and v is not None:
                vals.setdefault(name, []).append(float(v))
    if not vals:
        return None
    names = [c for c in CLASS_NAMES if c in vals]
    with plt.rc_context(_RC):
        h = 0.9 + 0.18 * len(names)
        fig, ax = plt.subplots(figsize=(7.5, h))
        fig.subplots_adjust(left=0.28, right=0.97, top=1 - 0.35 / h, bottom=0.5 / h)
        y = np.arange(len(names))
        ax.barh(y, [np.mean(vals[c]) for c in names], color=[PALETTE[CLASS_NAMES.index(c)] / 255 for c in names],
                edgecolor="#333", linewidth=0.4)
        ax.set_yticks(y, [f"{c} (n={len(vals[c])})" for c in names])
        ax.invert_yaxis()
        ax.set_xlim(0, 1)
        ax.set_xlabel("IoU against ground truth (mean over scans)")
        ax.set_title("Per-class IoU")
        return _svg(fig)


PLOTS = (("Class pixel frequency (train vs val)", class_frequency),
         ("Scan-to-body distance", distance_distribution),
         ("Labelled views", labelled_views),
         ("Per-class IoU against ground truth", class_iou))
