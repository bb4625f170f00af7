"""One row per scan for the report, from what the other stages left on disk.

Per scan folder: meta.json (source, stats, body, scan-to-body distances), body.npz (body size,
for the misaligned rule), labels/ and labels_fused/ (pixel counts per class, labelled views),
annotation/record.json (label source), annotation/fusion.json and annotation/scores.json
(agreement, consistency, IoU against ground truth). Per renders folder: failures.json. Per
shards folder: index.json (split, shard, exclusions).

The per-scan part (:func:`scan_row`) reads pixels, so it is cached in ``<out>/cache/<id>.json``
keyed by the size and mtime of every file it reads, and runs in worker processes.
"""
from __future__ import annotations

import json
import multiprocessing
import os
import re
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from hcdata import format as fmt
from hcdata.classes import IGNORE, NUM_CLASSES
from hcdata.edits import stale_fused, stale_labels
from hcdata.scans.discover import FIT_REPORT_FILE
from hcdata.scans.fitstate import meta_fit_refusal

from .thumbs import write_thumb

SCAN_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")  # as hcdata annotate accepts
CACHE_VERSION = 2  # 2: fit_refused, stale_labels
LABEL_DIRS = ("labels", "labels_fused")


def valid_id(name: str) -> bool:
    return bool(SCAN_ID.match(name))


def _stat_sig(path: Path) -> list:
    try:
        st = path.stat()
    except FileNotFoundError:
        return [path.name, None]
    except OSError as e:  # unreadable: never a cache hit, and the row says why
        return [path.name, f"unreadable ({e.strerror})", fmt.utc_now()]
    return [path.name, st.st_size, st.st_mtime_ns]


def _pngs(d: Path) -> list[Path]:
    """The PNGs of a label folder ([] when there is none); an unreadable one raises OSError."""
    try:
        return sorted(Path(e.path) for e in os.scandir(d) if e.name.endswith(".png") and e.is_file())
    except FileNotFoundError:
        if os.path.islink(d):
            raise OSError(40, "a symlink that leads nowhere", str(d)) from None
        return []


def _json(path: Path) -> dict | None:
    """A JSON object file, None when absent; a broken one raises ValueError naming the file."""
    try:
        obj = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: expected a JSON object")
    return obj


def _obj(x) -> dict:
    """A JSON object field, or {} when absent or of another type."""
    return x if isinstance(x, dict) else {}


def _num(x) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) else None


def _label_stats(files: list[Path], views: set[str]) -> tuple[list[str], list[int]]:
    """Views with at least one labelled pixel, and pixel counts per class over all maps."""
    counts = np.zeros(256, np.int64)
    labelled = []
    for p in files:
        if p.stem not in views:
            continue
        img = fmt.read_png(p)
        if img.dtype != np.uint8 or img.ndim != 2:
            raise fmt.FormatError(f"{p}: label map must be uint8 H×W, is {img.dtype}{list(img.shape)}")
        # cv2.calcHist: 1.1 ms against np.bincount's 1.9 ms on a 512² map (measured); its float32
        # counts are exact below 2^24 pixels per map
        c = cv2.calcHist([img], [0], None, [256], [0, 256]).ravel().astype(np.int64)
        if c[:IGNORE].sum():
            labelled.append(p.stem)
        counts += c
    return labelled, counts[:NUM_CLASSES].tolist()


def _label_source(record: dict | None, fused: bool) -> list[str]:
    out = []
    if record:
        src = record.get("label_source")
        pre = record.get("prelabel") if isinstance(record.get("prelabel"), dict) else {}
        mode = str(record.get("mode", ""))
        if src == "auto" and pre.get("source") == "body" or "prior" in mode:
            out.append("prior")
        elif src in ("manual", "auto"):
            out.append(src)
        elif record:
            out.append("manual")  # records from before label_source: the UI wrote them
    if fused:
        out.append("fused")
    return out


def _scores(scores: dict | None) -> tuple[float | None, dict]:
    """Consistency of the labels set and per-class IoU against ground truth (best set scored)."""
    sets = (scores or {}).get("sets") or {}
    cons, per_class = None, {}
    for name in ("labels_fused", "labels"):
        s = sets.get(name)
        if not isinstance(s, dict):
            continue
        if cons is None:
            cons = _num(s.get("consistency"))
        gt = ((s.get("against") or {}).get("gt_labels") or {})
        if not per_class and isinstance(gt.get("per_class_iou"), dict):
            per_class = {str(k): v for k, v in gt["per_class_iou"].items() if _num(v) is not None}
            per_class["_miou"] = _num(gt.get("miou"))
    return cons, per_class


def _fit_report_of(meta_path: Path) -> list[Path]:
    """The body_fit.json beside the source mesh (a fit refused after the render), when meta.json
    names a mesh; [] otherwise (the row reports a broken meta.json)."""
    try:
        mesh = json.loads(meta_path.read_text())["source"]["mesh"]
        return [Path(mesh).parent / FIT_REPORT_FILE] if isinstance(mesh, str) and mesh else []
    except (OSError, ValueError, KeyError, TypeError, RecursionError):
        return []


def scan_row(scan_dir: Path, out_dir: Path) -> dict:
    """The row of one finished scan folder (cached in out_dir/cache)."""
    scan_dir = Path(scan_dir)
    sid = scan_dir.name
    ann = scan_dir / "annotation"
    try:
        label_files = {d: _pngs(scan_dir / d) for d in LABEL_DIRS}
    except OSError as e:  # labels/ a file, a symlink loop, unreadable: this row alone is invalid
        why = f"{scan_dir}: {e.strerror or type(e).__name__}: {getattr(e, 'filename', '') or ''}".rstrip(": ")
        return {"id": sid, "status": "invalid", "problems": [why], "failure": why}
    meta_path = scan_dir / fmt.META_FILE
    watched = [meta_path, scan_dir / fmt.BODY_FILE, ann / "record.json", ann / "fusion.json",
               ann / "scores.json", ann / "prompts.json", ann / "prompts.journal",
               *label_files["labels"], *label_files["labels_fused"], *_fit_report_of(meta_path)]
    sig = [CACHE_VERSION] + [[os.path.relpath(p, scan_dir)] + _stat_sig(p)[1:] for p in watched]
    cache = out_dir / "cache" / f"{sid}.json"
    try:
        hit = json.loads(cache.read_text())
        row = hit["row"]
        if hit.get("sig") == sig and (not row.get("thumb") or (out_dir / row["thumb"]).is_file()):
            return row
    except (FileNotFoundError, ValueError, KeyError, TypeError):
        pass
    try:
        row = _read_row(scan_dir, out_dir, label_files)
    except Exception as e:  # noqa: BLE001 - one bad scan is a flagged row, never the end of the run
        why = f"{scan_dir}: {type(e).__name__}: {str(e).splitlines()[0][:160] if str(e) else ''}"
        row = {"id": scan_dir.name, "status": "invalid", "problems": [why], "failure": why}
    fmt.atomic_write_json(cache, {"sig": sig, "row": row})
    return row


def _read_row(scan_dir: Path, out_dir: Path, label_files: dict) -> dict:
    """A bad meta.json makes an ``invalid`` row naming the file, never a failed report: the
    same checks as every reader (hcdata.renders: safe camera names, field types and shapes)."""
    from hcdata.renders import check_meta, check_names

    where = scan_dir / fmt.META_FILE
    try:
        meta = fmt.read_meta(scan_dir)
        if meta.get("scan_id") != scan_dir.name:
            raise fmt.FormatError(f"{where}: scan_id {str(meta.get('scan_id'))[:80]!r} != folder")
        check_names(meta, where)
        check_meta(meta, where)
        return _meta_row(scan_dir, out_dir, label_files, meta)
    except fmt.FormatError as e:
        why = str(e).splitlines()[0]
    except (KeyError, TypeError, AttributeError, ValueError, IndexError, OverflowError, RecursionError) as e:
        why = f"{where}: unexpected content ({type(e).__name__}: {str(e).splitlines()[0][:120] if str(e) else ''})"
    return {"id": scan_dir.name, "status": "invalid", "problems": [why], "failure": why}


def _int(x) -> int | None:
    return x if isinstance(x, int) and not isinstance(x, bool) and 0 <= x < 1 << 62 else None


def _typed(stats: dict, key: str, check, problems: list, where: Path):
    """stats[key] when ``check`` accepts it; else None, and a problem naming the file and field."""
    if key not in stats or stats[key] is None:
        return None
    v = check(stats[key])
    if v is None:
        problems.append(f"{where}: stats.{key} {json.dumps(stats[key])[:40]} has the wrong type, shown as —")
    return v


def _meta_row(scan_dir: Path, out_dir: Path, label_files: dict, meta: dict) -> dict:
    sid = scan_dir.name
    row: dict = {"id": sid, "status": "rendered", "problems": []}
    cams = meta["cameras"]
    views = [str(c["name"]) for c in cams]
    src, stats = _obj(meta.get("source")), _obj(meta.get("stats"))
    body = _obj(meta.get("body"))
    s2b = _obj(body.get("scan_to_body"))
    scale = _num((meta.get("normalization") or {}).get("scale"))
    where, probs = scan_dir / fmt.META_FILE, row["problems"]
    row.update(
        layout=str(src.get("layout", "")), mesh=os.path.basename(str(src.get("mesh", ""))),
        mesh_sha256=str(src.get("mesh_sha256", "")), n_faces=_typed(stats, "n_faces", _int, probs, where),
        n_vertices=_typed(stats, "n_vertices", _int, probs, where),
        textured=_typed(stats, "textured", lambda x: x if isinstance(x, bool) else None, probs, where),
        extent=2.0 / scale if scale else None,  # longest side in source units
        body_kind=str(body.get("kind") or _obj(src.get("body")).get("kind") or "none")[:64],
        body_origin=("none" if not body else " ".join(str(x) for x in (
            body.get("origin") or "supplied", body.get("model") or "", body.get("model_version") or "") if x))[:96],
        s2b_median=_num(s2b.get("median")), s2b_p95=_num(s2b.get("p95")),
        misaligned_stored=body.get("misaligned") is True, n_views=len(views),
        width=cams[0].get("width") if cams else None, height=cams[0].get("height") if cams else None,
        thumb_view=views[0] if views else None)
    row["body_size"] = _body_size(scan_dir / fmt.BODY_FILE, row["problems"]) if body else None
    row["fit_refused"] = meta_fit_refusal(meta)
    row["stale_labels"] = stale_labels(scan_dir) or stale_fused(scan_dir)
    vset = set(views)
    try:
        row["labelled"], row["class_pixels"] = _label_stats(label_files["labels"], vset)
        row["fused"], row["fused_pixels"] = _label_stats(label_files["labels_fused"], vset)
    except fmt.FormatError as e:
        row["problems"].append(str(e))
        row.setdefault("labelled", [])
        row.update(class_pixels=row.get("class_pixels", []), fused=row.get("fused", []), fused_pixels=[])
    try:
        record = _json(scan_dir / "annotation" / "record.json")
        fusion = _json(scan_dir / "annotation" / "fusion.json")
        scores = _json(scan_dir / "annotation" / "scores.json")
    except ValueError as e:
        row["problems"].append(str(e))
        record = fusion = scores = None
    row["label_source"] = _label_source(record, bool(row["fused"]) or fusion is not None)
    cons, row["per_class_iou"] = _scores(scores)
    fusion = fusion or {}
    row["agreement"] = _num(fusion.get("agreement"))
    row["consistency"] = _num(fusion.get("consistency")) if cons is None else cons
    row["outliers"] = [str(v) for v in fusion.get("outliers", []) if str(v) in vset] \
        if isinstance(fusion.get("outliers"), list) else []
    row["thumb"] = write_thumb(scan_dir, meta, out_dir, row["problems"])
    return row


def _body_size(path: Path, problems: list) -> float | None:
    """Largest bounding-box extent of the normalized body (hcdata.body.Body.size)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            v = z["vertices"]
        return float(np.ptp(v, axis=0).max())
    except FileNotFoundError:
        return None
    except (OSError, KeyError, ValueError) as e:
        problems.append(f"{path}: unreadable body ({e})")
        return None


def _failed_rows(renders: Path) -> dict[str, dict]:
    """Rows of the scans failures.json lists (from the last render run)."""
    path = renders / "failures.json"
    try:
        items = json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except (ValueError, RecursionError) as e:  # UnicodeDecodeError is a ValueError
        raise ValueError(f"{path}: not valid JSON ({str(e)[:120] or 'nested too deeply'})") from None
    if not isinstance(items, list):
        raise ValueError(f"{path}: expected a list of {{scan_id, source, reason}}")
    out = {}
    for it in items:
        sid = str(it.get("scan_id", "")) if isinstance(it, dict) else ""
        if valid_id(sid):
            out[sid] = {"id": sid, "status": "failed", "problems": [],
                        "failure": str(it.get("reason", "unknown"))[:500],
                        "layout": str(it.get("source", ""))}
    return out


def shard_info(shards: Path | None) -> tuple[dict, dict, dict | None]:
    """(scan id -> {split, shard}, the manifest's exclusion record, its split settings) from
    shards/index.json."""
    if shards is None:
        return {}, {}, None
    from hcdata.shards import read_index

    index = read_index(shards)
    scans = {sid: {"split": e.get("split"), "shard": e.get("shard")} for sid, e in index["scans"].items()}
    return scans, index.get("excluded") or {}, index.get("split")


def collect(renders: Path, out_dir: Path, workers: int = 2) -> tuple[list[dict], list[str]]:
    """Every scan's row (sorted by id) and the problems found (one line each)."""
    from hcdata.renders import scan_entry_problem

    renders = Path(renders)
    problems: list[str] = []
    dirs, unreadable = [], {}
    for e in sorted(os.scandir(renders), key=lambda e: e.name):
        if e.name.startswith("."):
            continue
        try:
            is_dir = e.is_dir()
        except OSError:  # a symlink loop: named below, like any unreadable scan folder
            is_dir = True
        if not is_dir and not e.is_symlink():
            continue
        if not valid_id(e.name):
            problems.append(f"{renders}/{e.name[:60]!r}: folder name is not a valid scan id, left out")
            continue
        finished, why = scan_entry_problem(Path(e.path))
        if why:  # one bad scan folder is a flagged row, never the end of the report
            unreadable[e.name] = f"{e.path}: {why}"
        elif is_dir:
            dirs.append((Path(e.path), finished))
    try:
        failed = _failed_rows(renders)
    except (ValueError, OSError) as e:  # the scans still get their rows
        failed = {}
        problems.append(f"{str(e).splitlines()[0]} (failed renders not shown)")
    done = [d for d, finished in dirs if finished]
    dirs = [d for d, _ in dirs]
    if workers > 1 and len(done) > 8:
        # spawn, not fork: a caller that rendered or trained in this process holds threads
        # (GL, PNG writers, OpenCV, torch) whose locks a forked child inherits mid-use: the
        # pool then hangs (seen in bench_report after an in-process render).
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=cv2.setNumThreads,
                                 initargs=(1,)) as pool:
            rows = list(pool.map(scan_row, done, [out_dir] * len(done), chunksize=16))
    else:
        rows = [scan_row(d, out_dir) for d in done]
    by_id = {r["id"]: r for r in rows}
    for d in dirs:
        if d.name not in by_id and d.name not in failed:
            by_id[d.name] = {"id": d.name, "status": "incomplete", "problems": [],
                             "failure": "no meta.json: not rendered, or rendering did not finish"}
    for sid, why in unreadable.items():
        by_id[sid] = {"id": sid, "status": "invalid", "problems": [why], "failure": why}
    for sid, f in failed.items():  # a failed re-render keeps the old folder: show both
        row = by_id.setdefault(sid, f)
        if row is not f:
            row.update(status="failed", failure=f["failure"])
    for r in by_id.values():
        problems += [f"{r['id']}: {p}" for p in r.get("problems", [])]
    return [by_id[k] for k in sorted(by_id)], problems
