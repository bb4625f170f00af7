"""`hcdata render`: scans -> normalized, 36-view renders with every pass (docs/format.md).

One scan is rendered by :func:`render_scan` into a temporary folder that is renamed into place
when complete; :func:`render_all` runs many scans with worker processes (each holding one GL
renderer), resumes by skipping finished scans, and records failures without stopping.
"""
from __future__ import annotations

import os
import shutil
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hcdata import __version__, format as fmt, geometry
from hcdata.body.load import body_origin
from hcdata.renders import Camera, Normalization

from . import shading
from .gt_labels import find_gt_file, load_face_labels
from .rig import RigConfig, build_cameras


@dataclass
class RenderOptions:
    rig: RigConfig = field(default_factory=RigConfig)
    passes: tuple[str, ...] = fmt.DEFAULT_PASSES
    lit: bool = False  # also write rgb_lit
    no_body: bool = False
    body_models: Path | None = None  # SMPL/SMPL-X model files for parametric fits
    double_sided: str = "auto"  # auto (if not watertight) | always | never

    def resolved_passes(self, has_body: bool, has_gt: bool = False) -> tuple[str, ...]:
        passes = [p for p in self.passes if has_body or p not in fmt.BODY_PASSES + ("prior",)]
        if has_gt and "gt_labels" not in passes:
            passes.append("gt_labels")
        if self.lit and "rgb_lit" not in passes:
            passes.append("rgb_lit")
        return tuple(passes)


@dataclass
class ScanResult:
    scan_id: str
    status: str  # rendered | skipped | failed
    reason: str = ""
    seconds: float = 0.0
    warnings: list[str] = field(default_factory=list)
    n_views: int = 0
    fatal: bool = False  # the run cannot go on (disk full): render_all stops and raises DiskFull


class DiskFull(OSError):
    """Rendering stopped on a full disk; finished scans are published, nothing half-done is."""


def normalization_for(vertices: np.ndarray) -> Normalization:
    """Centre the bounding box, scale its largest half-extent to 1 (docs/format.md)."""
    lo, hi = vertices.min(0), vertices.max(0)
    half = float((hi - lo).max()) / 2.0
    if not np.isfinite(half) or half <= 0:
        raise ValueError("scan has zero extent")
    return Normalization(center=(lo + hi) / 2.0, scale=1.0 / half)


def _scan_surface(scan_mesh, norm: Normalization) -> tuple[shading.Surface, bool]:
    verts = geometry.transform_points(norm.matrix, scan_mesh.vertices)
    surf = shading.Surface.from_arrays(verts, scan_mesh.faces, vertex_colors=scan_mesh.vertex_colors,
                                       uv=scan_mesh.uv, texture=scan_mesh.texture)
    return surf, shading.is_closed(surf.welded_faces)


def body_surface(body) -> shading.Surface:
    return shading.Surface.from_arrays(body.vertices, body.faces, vertex_labels=np.asarray(body.parts, np.uint8))


def _load_body(source, opts: RenderOptions):
    if opts.no_body or source.body_path is None:
        return None
    from hcdata import body as body_mod

    return body_mod.load_body(source.body_path, model_dir=opts.body_models, kind_hint=source.body_kind_hint)


def render_views(renderer, scan: shading.Surface, body: shading.Surface | None,
                 cameras: list[Camera], passes: tuple[str, ...], scan_double_sided: bool,
                 face_labels: dict[str, np.ndarray] | None = None):
    """Yield (camera, {pass: decoded array}) for each camera. The renderer is reused.
    ``face_labels`` maps a per-triangle pass (gt_labels, prior) to one uint8 id per scan face."""
    renderer.set_mesh("scan", scan.vertices, scan.faces, double_sided=scan_double_sided)
    if body is not None:
        renderer.set_mesh("body", body.vertices, body.faces, double_sided=False)
    for cam in cameras:
        out: dict[str, np.ndarray] = {}
        ids = renderer.face_ids("scan", cam.K, cam.w2c)
        hits = shading.intersect(scan, ids, cam.K, cam.w2c)
        out["alpha"] = (hits.mask * 255).astype(np.uint8)
        out["face_id"] = ids + 1  # the same draw as every pass: triangle index + 1, 0 = background
        out["depth"] = shading.scatter(hits, hits.depth.astype(np.float32), 0.0)
        n = shading.normals(scan, hits)
        if "normal" in passes:
            out["normal"] = shading.scatter(hits, n.astype(np.float32), 0.0)
        if "rgb" in passes or "rgb_lit" in passes:
            rgb = shading.albedo(scan, hits)
            out["rgb"] = shading.scatter(hits, rgb, 0)
            if "rgb_lit" in passes:
                out["rgb_lit"] = shading.scatter(hits, shading.headlight(rgb, n, hits), 0)
        for p, per_face in (face_labels or {}).items():
            out[p] = shading.scatter(hits, per_face[hits.face], 0, np.uint8)  # 0: Background
        if body is not None and any(p in passes for p in fmt.BODY_PASSES):
            out.update(body_images(renderer, body, cam))
        yield cam, {p: out[p] for p in passes}


def body_images(renderer, body: shading.Surface, cam: Camera) -> dict[str, np.ndarray]:
    """The body passes of one view (body_depth, body_normal, parts), decoded; the body must
    have been uploaded as ``renderer.set_mesh("body", ...)``. Shared with hcdata ingest."""
    bids = renderer.face_ids("body", cam.K, cam.w2c)
    bh = shading.intersect(body, bids, cam.K, cam.w2c)
    return {"body_depth": shading.scatter(bh, bh.depth.astype(np.float32), 0.0),
            "body_normal": shading.scatter(bh, shading.normals(body, bh).astype(np.float32), 0.0),
            "parts": shading.scatter(bh, shading.labels(body, bh), 255, np.uint8)}


def render_scan(source, out_root: Path, opts: RenderOptions, renderer) -> ScanResult:
    """Render one scan into ``out_root/<scan_id>`` atomically. Raises on bad input."""
    from .guard import scan_claim

    fmt.check_name("scan id", source.scan_id, source.mesh_path or source.scan_id)
    with scan_claim(out_root, source.scan_id):
        return _render_claimed(source, out_root, opts, renderer)


def _render_claimed(source, out_root: Path, opts: RenderOptions, renderer) -> ScanResult:
    from hcdata.scans import load_scan_mesh

    from .guard import check_complete, dead_temps

    t0 = time.perf_counter()
    warnings: list[str] = []
    source.check()
    scan_mesh = load_scan_mesh(source.mesh_path)
    warnings += scan_mesh.warnings
    body = _load_body(source, opts)
    norm = normalization_for(scan_mesh.vertices)
    scan, watertight = _scan_surface(scan_mesh, norm)
    body_meta = None
    joints = None
    if body is not None:
        from hcdata.body import scan_to_body_distance

        body = body.transformed(norm.matrix)
        joints = body.joints
        dist = scan_to_body_distance(scan.vertices, body)
        if dist.get("misaligned"):
            warnings.append(f"body fit looks misaligned: scan-to-body distance median "
                            f"{dist['median']:.3f}, p95 {dist['p95']:.3f} (normalized units)")
        origin = body_origin(source.body_path)  # reads the fit report once; meta and source both show it
        body_meta = {"kind": body.kind, "topology": body.topology, "n_vertices": int(len(body.vertices)),
                     "scan_to_body": {k: float(v) for k, v in dist.items() if k != "misaligned"},
                     "misaligned": bool(dist.get("misaligned", False)),
                     **origin,
                     "joints": {k: np.asarray(v).tolist() for k, v in joints.items()}}
    fit_refused = None
    if body is None and not opts.no_body:
        from hcdata.scans.fitstate import REFUSED_FIX, fit_refusal

        fit_refused = fit_refusal(Path(source.mesh_path).parent)
        if fit_refused:
            warnings.append(f"`hcdata fit` refused this scan ({fit_refused}): rendered without a body "
                            f"prior; {REFUSED_FIX}")
    body_surf = body_surface(body) if body is not None else None
    gt_path = find_gt_file(source.mesh_path)
    passes = opts.resolved_passes(body is not None, gt_path is not None)
    face_labels = {}
    if gt_path is not None:
        face_labels["gt_labels"] = load_face_labels(gt_path, source.mesh_path, scan_mesh.vertices, scan_mesh.faces)
    if "prior" in passes:
        from hcdata.body.garment import face_albedo, garment_prior

        face_labels["prior"] = garment_prior(scan.vertices, scan.faces, face_albedo(scan), body,
                                             welded_faces=scan.welded_faces)

    cameras = build_cameras(opts.rig, scan.vertices, joints)
    for cam in cameras:
        fmt.check_name("view name", cam.name, "rig")
    double = {"always": True, "never": False}.get(opts.double_sided, not watertight)

    out_root = Path(out_root)
    out_root.mkdir(parents=True, exist_ok=True)
    # A killed run leaves its temp folder behind; we hold this scan's claim, so any earlier
    # temp folder of exactly this scan (escaped glob, exact match) is dead and can go.
    for stale in dead_temps(out_root, source.scan_id):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = out_root / f".tmp-{source.scan_id}-{os.getpid()}"
    tmp.mkdir()
    try:
        # PNG encoding releases the GIL: overlap it with the next view's GL and shading work.
        with ThreadPoolExecutor(max_workers=_WRITER_THREADS) as writer:
            pending = []
            for cam, images in render_views(renderer, scan, body_surf, cameras, passes, double, face_labels):
                for p, img in images.items():
                    pending.append(writer.submit(fmt.write_png, fmt.pass_path(tmp, p, cam.name),
                                                 fmt.encode(p, img)))
                # keep memory bounded: at most ~4 views of images waiting to be written
                while len(pending) > 4 * len(images):
                    pending.pop(0).result()
            for fut in pending:
                fut.result()
        if body is not None:
            np.savez(tmp / fmt.BODY_FILE, **body.to_npz_dict())
        if "face_id" in passes:
            # what label fusion needs beyond the face ids: which triangles touch (welded corners)
            np.savez_compressed(tmp / fmt.SURFACE_FILE, faces=scan.welded_faces.astype(np.int32))
        meta = {
            "format": fmt.FORMAT_NAME, "version": fmt.FORMAT_VERSION, "scan_id": source.scan_id,
            "passes": list(passes), "normalization": norm.to_json(),
            "cameras": [c.to_json() for c in cameras], "rig": opts.rig.to_json(),
            "source": {
                "layout": source.layout, "mesh": str(source.mesh_path),
                "mesh_sha256": fmt.sha256_file(Path(source.mesh_path)),
                "body": None if body is None else {
                    "kind": body.kind, "path": str(source.body_path),
                    "sha256": fmt.sha256_file(Path(source.body_path)), **origin},
                "gt_labels": None if gt_path is None else {
                    "path": str(gt_path), "sha256": fmt.sha256_file(gt_path)},
                **({"fit": {"status": "refused", "reason": fit_refused}} if fit_refused else {}),
            },
            "body": body_meta,
            "stats": {"n_vertices": int(len(scan.vertices)), "n_faces": int(len(scan.faces)),
                      "textured": scan.texture is not None, "double_sided": double,
                      "render_s": round(time.perf_counter() - t0, 3), "warnings": warnings},
            "tool": {"name": "hcdata", "version": __version__},
        }
        check_complete(tmp, passes, [c.name for c in cameras])
        fmt.atomic_write_json(tmp / fmt.META_FILE, meta)
        fmt.publish_dir(tmp, out_root / source.scan_id)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return ScanResult(source.scan_id, "rendered", seconds=time.perf_counter() - t0,
                      warnings=warnings, n_views=len(cameras))


# ---------------------------------------------------------------- many scans
def select_part(sources, part: tuple[int, int] | None, key=lambda s: s.scan_id) -> list:
    """Deterministic ``i/n`` share of the scans (sorted by ``key``, the scan id, every n-th from
    i) for job arrays; all of them without a part."""
    if part is None:
        return list(sources)
    i, n = part
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"--part {i}/{n}: need 0 <= i < n")
    return [s for k, s in enumerate(sorted(sources, key=key)) if k % n == i]


def _one_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return msg if type(e).__name__ in ("ScanError", "BodyError") else f"{type(e).__name__}: {msg}"


_WORKER_RENDERER = None
# PNG writer threads per process: two overlap encoding with shading in a lone process; in a
# pool of one process per core, more threads than cores only add contention.
_WRITER_THREADS = 2


def _worker_init(width: int, height: int, gl_threads: int | None = None) -> None:
    global _WORKER_RENDERER, _WRITER_THREADS
    if gl_threads:
        _WRITER_THREADS = 1
        # llvmpipe starts one raster thread per core in every process: with one process per
        # core that oversubscribes the machine, so each worker keeps to its share.
        os.environ["LP_NUM_THREADS"] = str(gl_threads)
    from .raster_gl import FaceIdRenderer

    _WORKER_RENDERER = FaceIdRenderer(width, height)


def _render_guarded(args) -> ScanResult:
    source, out_root, opts = args
    t0 = time.perf_counter()
    if os.environ.get("HCDATA_TEST_DIE_ON") == source.scan_id:  # tests: a worker killed by the OS
        os.kill(os.getpid(), 9)
    try:
        return render_scan(source, out_root, opts, _WORKER_RENDERER)
    except Exception as e:  # one bad scan never stops the others
        if fmt.is_disk_full(e):
            return ScanResult(source.scan_id, "failed", f"disk full: {fmt.with_path(e, out_root)}",
                              time.perf_counter() - t0, fatal=True)
        return ScanResult(source.scan_id, "failed", _one_line(e), time.perf_counter() - t0,
                          warnings=[traceback.format_exc(limit=3)])


def _worker_died(args) -> ScanResult:
    return ScanResult(args[0].scan_id, "failed", "the worker process rendering it died (killed by the OS, "
                      "e.g. out of memory, or kill -9)")


def _differs(out_root: Path, source) -> str | None:
    """Why a finished render of this scan id is not this source's, or None when it is."""
    try:
        old = fmt.read_meta(Path(out_root) / source.scan_id).get("source", {})
    except fmt.FormatError:
        return None
    if source.mesh_path is None or old.get("mesh") == str(source.mesh_path):
        return None  # same file: resume does not rehash every mesh
    if old.get("mesh_sha256") == fmt.sha256_file(Path(source.mesh_path)):
        return None
    return (f"scan id already rendered from a different mesh ({old.get('mesh')}, other sha256) than "
            f"{source.mesh_path}: not overwritten; rename one scan or use --force")


def is_done(out_root: Path, scan_id: str) -> bool:
    return (Path(out_root) / scan_id / fmt.META_FILE).is_file()


def render_all(sources: list, out_root: Path, opts: RenderOptions, workers: int = 1,
               force: bool = False, on_result=None) -> list[ScanResult]:
    """Render every source not yet finished (or all with ``force``); returns one result each.

    ``on_result(result, done, total)`` is called as results arrive (the CLI's progress bar).
    """
    out_root = Path(out_root)
    out_root.mkdir(parents=True, exist_ok=True)
    results: list[ScanResult] = []
    todo = []
    for s in sources:
        if not force and is_done(out_root, s.scan_id):
            why = _differs(out_root, s)
            results.append(ScanResult(s.scan_id, "failed", why) if why else
                           ScanResult(s.scan_id, "skipped", "already rendered"))
        else:
            todo.append(s)
    total = len(sources)
    if on_result:
        for r in results:
            on_result(r, len(results), total)
    from .pool import run_tasks

    tasks = [(s, out_root, opts) for s in todo]
    results, fatal = run_tasks(_render_guarded, tasks, workers, _worker_init, (opts.rig.width, opts.rig.height),
                               _worker_died, lambda: _WORKER_RENDERER.close(), on_result, results, total)
    note = _write_failures(out_root, sources, results)
    if fatal is not None:
        done = sum(r.status == "rendered" for r in results)
        raise DiskFull(f"{fatal.reason}; stopped: {done} scans rendered, {total - len(results)} not started, "
                       f"nothing half-published (a rerun skips finished scans){note}")
    return results


def _write_failures(out_root: Path, sources: list, results: list[ScanResult]) -> str:
    """failures.json: this run's failures, plus earlier entries of scans this run did not try
    (another --part's), under a lock so parts finishing together do not lose entries."""
    import json

    from .guard import waiting_lock
    by_id = {s.scan_id: s for s in sources}
    path = out_root / "failures.json"
    mine = [{"scan_id": r.scan_id, "reason": r.reason,
             "source": str(by_id[r.scan_id].mesh_path or by_id[r.scan_id].scan_id)}
            for r in results if r.status == "failed"]
    try:
        with waiting_lock(out_root / ".lock-failures"):
            try:
                old = json.loads(path.read_text())
                old = [e for e in old if isinstance(e, dict) and e.get("scan_id") not in by_id]
            except (OSError, ValueError):
                old = []
            fmt.atomic_write_json(path, sorted(old + mine, key=lambda e: str(e["scan_id"])))
    except OSError as e:
        if fmt.is_disk_full(e):
            return f"; {path} not updated either (disk full)"
        raise
    return ""
