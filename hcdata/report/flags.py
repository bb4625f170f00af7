"""The report's flags: each a rule in plain words, with its threshold and, per scan, its reason.

    for flag, reason in flag_row(row, duplicates): ...

Rows come from hcdata.report.collect. Thresholds come from the stage that owns them (the
misaligned rule is hcdata.body.body's, the same one the renderer stores as ``misaligned``).
"""
from __future__ import annotations

from hcdata.body.body import MISALIGNED_MEDIAN, MISALIGNED_P95

# Cross-view consistency of labels (share of reprojected pixels with the same class; ground
# truth scores ~0.997) and fusion agreement (share of labelled pixels the fusion kept) below
# this are flagged: a tenth of the surface disagreeing is more than view-edge noise.
MIN_CONSISTENCY = 0.90
MIN_AGREEMENT = 0.90

RULES: dict[str, str] = {
    "misaligned": (f"the body fit is off the scan: scan-to-body median distance above "
                   f"{MISALIGNED_MEDIAN:.1%} or p95 above {MISALIGNED_P95:.0%} of the body size "
                   f"(hcdata/body/body.py; the renderer stores the same test as body.misaligned)"),
    "failed": "the last render failed (renders/failures.json) or the folder has no valid meta.json",
    "unlabelled": "no view has a labelled pixel, in labels/ or labels_fused/",
    "inconsistent": (f"labels disagree across views: cross-view consistency below "
                     f"{MIN_CONSISTENCY:.2f} or fusion agreement below {MIN_AGREEMENT:.2f} "
                     f"(annotation/scores.json, annotation/fusion.json; only when present)"),
    "untextured": "the source mesh has no texture (meta.json stats.textured is false): rgb is vertex colour or flat",
    "duplicate": "another scan id was rendered from the same source mesh (same mesh_sha256)",
    "fit_refused": ("`hcdata fit` refused the scan, so it has no body prior (meta.json source.fit, or the "
                    "body_fit.json beside the source mesh); fit skips it on later runs: fix the scan and "
                    "`hcdata fit --force`, or exclude it"),
    "stale_labels": ("the label maps lack edits the labeller acknowledged (annotation/prompts.journal not "
                     "empty, or prompts.json newer than record.json's labels_seq): pack and hcdata labels "
                     "refuse the scan until `hcdata annotate --scan ID --no-ui` replays them"),
}
FLAGS = tuple(RULES)


def misaligned(row: dict) -> str | None:
    med, p95, size = row.get("s2b_median"), row.get("s2b_p95"), row.get("body_size")
    if med is None or p95 is None:
        return "stored as misaligned by the renderer" if row.get("misaligned_stored") else None
    if size:
        over = []
        if med > MISALIGNED_MEDIAN * size:
            over.append(f"median {med:.3f} = {med / size:.1%} of the body size (limit {MISALIGNED_MEDIAN:.1%})")
        if p95 > MISALIGNED_P95 * size:
            over.append(f"p95 {p95:.3f} = {p95 / size:.1%} of the body size (limit {MISALIGNED_P95:.0%})")
        if over:
            return "scan-to-body " + "; ".join(over)
    if row.get("misaligned_stored"):
        return f"stored as misaligned by the renderer (median {med:.3f}, p95 {p95:.3f})"
    return None


def failed(row: dict) -> str | None:
    if row["status"] in ("failed", "incomplete", "invalid"):
        return row.get("failure") or row["status"]
    return None


def unlabelled(row: dict) -> str | None:
    if row["status"] == "rendered" and not row.get("labelled") and not row.get("fused"):
        return f"0 of {row.get('n_views', 0)} views labelled"
    return None


def inconsistent(row: dict) -> str | None:
    out = []
    if row.get("consistency") is not None and row["consistency"] < MIN_CONSISTENCY:
        out.append(f"cross-view consistency {row['consistency']:.3f} < {MIN_CONSISTENCY:.2f}")
    if row.get("agreement") is not None and row["agreement"] < MIN_AGREEMENT:
        out.append(f"fusion agreement {row['agreement']:.3f} < {MIN_AGREEMENT:.2f}")
    if out and row.get("outliers"):
        out.append("outlier views " + ", ".join(row["outliers"][:6]))
    return "; ".join(out) or None


def untextured(row: dict) -> str | None:
    return "no texture on the source mesh" if row.get("textured") is False else None


def fit_refused(row: dict) -> str | None:
    return f"fit refused: {row['fit_refused']}" if row.get("fit_refused") else None


def stale_labels(row: dict) -> str | None:
    return row.get("stale_labels") or None


def duplicate_groups(rows: list[dict]) -> dict[str, list[str]]:
    """Scan id -> every id rendered from the same source mesh (by mesh_sha256), itself included."""
    by_sha: dict[str, list[str]] = {}
    for r in rows:
        if r.get("mesh_sha256"):
            by_sha.setdefault(r["mesh_sha256"], []).append(r["id"])
    return {sid: ids for ids in by_sha.values() if len(ids) > 1 for sid in ids}  # one list per group


def flag_row(row: dict, duplicates: dict[str, list[str]]) -> list[tuple[str, str]]:
    """(flag, reason) pairs for one row, in FLAGS order."""
    out = []
    for name, rule in (("misaligned", misaligned), ("failed", failed), ("unlabelled", unlabelled),
                       ("inconsistent", inconsistent), ("untextured", untextured),
                       ("fit_refused", fit_refused), ("stale_labels", stale_labels)):
        why = rule(row)
        if why:
            out.append((name, why))
    if row["id"] in duplicates:
        group = duplicates[row["id"]]
        others = [o for o in group[:6] if o != row["id"]][:5]
        more = f" and {len(group) - 1 - len(others)} more" if len(group) - 1 > len(others) else ""
        out.append(("duplicate", "same source mesh as " + ", ".join(others) + more))
    return out
