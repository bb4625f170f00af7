"""`hcdata fit`: one scan folder at a time -> body_fit.obj + body_fit.json (docs/body.md).

    results = fit_all(discover_scans(root), FitOptions(model="anny"), workers=2)

Per scan: render the scan alone with the fit rig (hcdata/fit/views.py), detect 2D keypoints
(keypoints.py), triangulate them robustly (triangulate.py), fit the body (fitter.py), measure the
scan-to-body distance with the renderer's own test, then write the body mesh (scan's units) and
the report atomically into the scan folder. A scan is refused, with the reason in its report and
no body written, where no person is found, the views do not agree, or the fit would be flagged
misaligned. Scans that already have a body (a supplied fit) are left alone; finished reports are
skipped unless ``force`` or the mesh changed since (its sha256 differs from the report's).
"""
from __future__ import annotations

import os
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from hcdata import __version__, format as fmt
from hcdata.scans.discover import FIT_BODY_FILE, FIT_REPORT_FILE

from .fitter import FitConfig

REPORT_VERSION = 1
MODELS = ("anny", "smplx", "smpl")


@dataclass
class FitOptions:
    model: str = "anny"
    body_models: Path | None = None  # SMPL/SMPL-X model files (--model smpl|smplx)
    gender: str = "neutral"
    size: int = 384  # render size of the fit views
    min_pose_views: int = 4  # views where the detector finds a person
    min_keypoints: int = 13  # of 17 agreeing across >= 2 views
    pose_flag: float = 0.5
    pose_model: Path | None = None
    turn_views: bool = True  # look a second time with the rig turned to the person's facing
    fit: FitConfig = field(default_factory=FitConfig)


@dataclass
class FitScanResult:
    scan_id: str
    status: str  # fitted | refused | skipped | failed
    reason: str = ""
    seconds: float = 0.0
    report: dict = field(default_factory=dict)


class Refused(Exception):
    """This scan gets no body: the reason goes into its report."""


_MODEL = {}
_DETECTOR = None
_RENDERER = None


def load_model(opts: FitOptions):
    key = (opts.model, str(opts.body_models), opts.gender)
    if key not in _MODEL:
        if opts.model == "anny":
            from hcdata.body.anny import AnnyModel

            _MODEL[key] = AnnyModel.load()
        elif opts.model in ("smpl", "smplx"):
            from hcdata.body.body import BodyError
            from hcdata.body.model import find_model_file, load_model_cached

            from .smpl_torch import SmplModel

            if opts.body_models is None:
                raise BodyError(opts.model, f"--model {opts.model} needs --body-models DIR (the SMPL/SMPL-X "
                                            "model files); the default --model anny needs none")
            _MODEL[key] = SmplModel(load_model_cached(find_model_file(Path(opts.body_models), opts.model,
                                                                       opts.gender)))
        else:
            raise ValueError(f"--model {opts.model}: choose one of {', '.join(MODELS)}")
    return _MODEL[key]


def _detector(opts: FitOptions):
    global _DETECTOR
    if _DETECTOR is None:
        from .keypoints import PoseDetector

        _DETECTOR = PoseDetector.load(opts.pose_model)
    return _DETECTOR


def skin_faces(surface, nose: np.ndarray | None, radius: float = 0.06, max_de: float = 14.0) -> np.ndarray:
    """Triangles whose albedo is close (Lab ΔE) to the face's: the skin the body may lie on."""
    from hcdata.body.garment import _lab, face_albedo

    if nose is None or not np.isfinite(nose).all():
        return np.zeros(len(surface.faces), bool)
    lab = _lab(face_albedo(surface))
    centres = surface.vertices[surface.faces].mean(1)
    near = np.linalg.norm(centres - nose, axis=1) < radius
    if near.sum() < 5:
        return np.zeros(len(surface.faces), bool)
    ref = np.median(lab[near], axis=0)
    return np.linalg.norm(lab - ref, axis=1) < max_de


@dataclass
class Observed:
    """What `fit_scan` sees of a scan before fitting: its normalized surface, the triangulated
    keypoints and the surface samples (bench/diag_fit_turns.py caches these)."""
    surf: object  # hcdata.render.shading.Surface, normalized frame
    norm: object  # hcdata.render.run.Normalization
    tri: object  # triangulate.Triangulation
    samples: object  # fitter.ScanSamples
    skin: np.ndarray  # F bool
    rep: dict
    t_detect: float


def observe_scan(source, opts: FitOptions, renderer=None) -> Observed:
    """Render, detect, triangulate and sample one scan; raises Refused (no person, views disagree)."""
    from hcdata.render.run import _scan_surface, normalization_for
    from hcdata.scans import load_scan_mesh

    from .fitter import ScanSamples
    from .keypoints import COCO
    from .normals import orient_normals
    from .triangulate import facing_yaw, triangulate
    from .views import render_scan_views

    t0 = time.perf_counter()
    source.check()
    mesh = load_scan_mesh(source.mesh_path)
    norm = normalization_for(mesh.vertices)
    surf, watertight = _scan_surface(mesh, norm)
    det = _detector(opts)

    def look(yaw):
        views = render_scan_views(surf, opts.size, double_sided=not watertight, renderer=renderer, yaw_deg=yaw)
        dets = []
        for cam, rgb, alpha in views:
            d = det.detect(rgb, alpha)
            dets.append(d if d is not None and d.flag >= opts.pose_flag else None)
        return views, dets

    views, dets = look(0.0)
    n_found = sum(d is not None for d in dets)
    rep = {"views": len(views), "views_with_pose": n_found}
    if n_found < opts.min_pose_views:
        raise Refused(f"no person found: the pose model finds one in {n_found} of {len(views)} views "
                      f"(need {opts.min_pose_views})", rep)
    tri = triangulate([c for c, _, _ in views], dets)
    yaw = facing_yaw(tri) if opts.turn_views else None
    if yaw is not None:  # look again with the rig turned to the person's facing (views.py)
        views2, dets2 = look(yaw)
        tri2 = triangulate([c for c, _, _ in views2], dets2)
        if tri2.valid.sum() >= tri.valid.sum() and facing_yaw(tri2) is not None:
            views, dets, tri = views2, dets2, tri2
            rep.update(views_turned_deg=round(yaw, 1), views_with_pose=sum(d is not None for d in dets))
    t_detect = time.perf_counter() - t0
    n_valid = int(tri.valid.sum())
    rep.update(keypoints_agreeing=n_valid, views_read_mirrored=int(sum(tri.swapped)),
               reproj_px=float(np.nanmedian(tri.reproj_px)) if n_valid else None,
               keypoints={n: {"xyz": tri.points[k].tolist(), "views": int(tri.n_inliers[k])}
                          for k, n in enumerate(COCO) if tri.valid[k]})
    torso = [COCO.index(n) for n in ("left_shoulder", "right_shoulder", "left_hip", "right_hip")]
    if n_valid < opts.min_keypoints or not tri.valid[torso].all():
        raise Refused(f"views disagree: only {n_valid} of {len(COCO)} keypoints agree across >= 2 views "
                      f"(need {opts.min_keypoints} incl. shoulders and hips)", rep)
    nose = tri.points[0] if tri.valid[0] else None
    skin = skin_faces(surf, nose)
    samples = ScanSamples.from_surface(surf.vertices, surf.faces, surf.face_normals, skin,
                                       n=opts.fit.n_scan_points, seed=opts.fit.seed)
    samples.normals, rep["scan_normals"] = orient_normals(samples.points, samples.normals, tri.points, tri.valid)
    return Observed(surf, norm, tri, samples, skin, rep, t_detect)


def fit_scan(source, opts: FitOptions, renderer=None) -> dict:
    """Fit one scan; returns its report (status fitted) or raises Refused / ScanError."""
    t0 = time.perf_counter()
    obs = observe_scan(source, opts, renderer)
    rep, v_norm = fit_observed(obs, opts)
    if rep["misaligned"]:
        raise Refused(rep.pop("refusal"), rep)
    model = load_model(opts)
    inv = np.linalg.inv(obs.norm.matrix)
    v_src = v_norm @ inv[:3, :3].T + inv[:3, 3]
    scan_dir = Path(source.mesh_path).parent
    lines = [f"# hcdata fit {__version__}: {opts.model} {rep['model_version']}, {model.topology} topology"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v_src]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in model.faces]
    fmt.atomic_write_bytes(scan_dir / FIT_BODY_FILE, ("\n".join(lines) + "\n").encode())
    rep["body"] = FIT_BODY_FILE
    rep["seconds"]["total"] = round(time.perf_counter() - t0, 2)
    return rep


def fit_observed(obs: Observed, opts: FitOptions) -> tuple[dict, np.ndarray]:
    """Fit the body to an observed scan: (report, body vertices in the normalized frame). The
    report's ``misaligned`` says whether to refuse; ``refusal`` then holds the reason."""
    from hcdata.body import body_from_vertices, scan_to_body_distance
    from hcdata.body.body import MISALIGNED_MEDIAN, MISALIGNED_P95

    from .fitter import fit_body
    from .keypoints import COCO
    from .verdict import far_scan_parts, refusal, stage_summary

    rep, tri, surf = dict(obs.rep), obs.tri, obs.surf
    model = load_model(opts)
    kp = np.where(tri.valid[:, None], tri.points, np.nan)
    t1 = time.perf_counter()
    res = fit_body(model, kp, tri.valid.astype(float), obs.samples, opts.fit)
    t_fit = time.perf_counter() - t1
    body_n = body_from_vertices(res.vertices, model.faces, "mesh")
    dist = scan_to_body_distance(surf.vertices, body_n)
    height = float(np.ptp(res.vertices[:, 1]))  # normalized units
    mm = 1750.0 / max(height, 1e-9)  # normalized unit -> mm at 1.75 m
    rep.update(model=opts.model, model_version=getattr(model, "version", ""), topology=model.topology,
               scan_to_body={k: float(v) for k, v in dist.items() if k != "misaligned"},
               scan_to_body_mm_at_1_75m={k: round(float(v) * mm, 1) for k, v in dist.items() if k != "misaligned"},
               misaligned=bool(dist["misaligned"]),
               keypoint_residual_mm_at_1_75m=round(float(np.nanmedian(res.kp_error)) * mm, 1),
               keypoint_error_mm_at_1_75m={n: round(float(e) * mm, 1) for n, e in zip(COCO, res.kp_error)
                                           if np.isfinite(e)},
               skin_fraction=round(float(obs.skin.mean()), 3), params=res.params, losses=res.losses,
               seconds={"render_detect": round(obs.t_detect, 2), "fit": round(t_fit, 2)})
    rep["stages"] = stage_summary(res.trace, mm)
    if dist["misaligned"]:
        size = body_n.size
        limits = {"median": MISALIGNED_MEDIAN * size, "p95": MISALIGNED_P95 * size}
        off = far_scan_parts(surf.vertices, body_n, limits["p95"])
        rep["scan_off_body"] = [{"part": p, "share": round(sh, 4), "p95_mm": round(p95 * mm, 1)} for p, sh, p95 in off]
        rep["refusal"] = refusal(dist, limits, rep["keypoint_error_mm_at_1_75m"], off, mm)
    return rep, res.vertices


def _report(source, status: str, reason: str, rep: dict, opts: FitOptions, seconds: float) -> dict:
    return {"format": "hcdata-body-fit", "version": REPORT_VERSION, "scan_id": source.scan_id,
            "status": status, "reason": reason, "mesh": str(source.mesh_path),
            "mesh_sha256": fmt.sha256_file(Path(source.mesh_path)), "model": opts.model,
            "tool": {"name": "hcdata", "version": __version__}, "created": fmt.utc_now(),
            "seconds": round(seconds, 2), **{k: v for k, v in rep.items() if k not in ("seconds",)},
            "timing": rep.get("seconds", {})}


def read_report(scan_dir: Path) -> dict | None:
    import json

    try:
        return json.loads((Path(scan_dir) / FIT_REPORT_FILE).read_text())
    except (OSError, ValueError):
        return None


def fit_one(source, opts: FitOptions, force: bool = False, renderer=None) -> FitScanResult:
    """Fit, refuse or skip one scan, writing its report; never raises for a bad scan."""
    from hcdata.render.guard import ScanBusy, _lock_file

    t0 = time.perf_counter()
    if source.error or source.mesh_path is None:
        return FitScanResult(source.scan_id, "failed", source.error or "no scan mesh")
    scan_dir = Path(source.mesh_path).parent
    if source.body_path is not None and Path(source.body_path).name != FIT_BODY_FILE:
        return FitScanResult(source.scan_id, "skipped", f"has a body: {source.body_path}")
    old = read_report(scan_dir)
    note = ""
    if old and not force and old.get("status") in ("fitted", "refused"):
        was = old.get("mesh_sha256")
        try:
            now = fmt.sha256_file(Path(source.mesh_path))
        except OSError as e:
            return FitScanResult(source.scan_id, "failed", f"{source.mesh_path}: unreadable ({e.strerror})")
        if not isinstance(was, str) or was == now:
            return FitScanResult(source.scan_id, "skipped",
                                 f"already {old['status']} ({FIT_REPORT_FILE}; --force refits)")
        # the report is of another mesh: its verdict (and body) no longer hold
        note = (f"the mesh changed since it was {old['status']} (sha256 {was[:12]}… in {FIT_REPORT_FILE}, "
                f"now {now[:12]}…): refitted")
    try:
        fmt.check_name("scan id", source.scan_id, source.mesh_path)
        with _lock_file(scan_dir / ".lock-body_fit", wait=False,
                        busy_message=f"{scan_dir}: another `hcdata fit` holds this scan; rerun later"):
            try:
                rep = fit_scan(source, opts, renderer)
                status, reason = "fitted", ""
            except Refused as e:
                status, reason, rep = "refused", str(e.args[0]), e.args[1]
                if (scan_dir / FIT_BODY_FILE).is_file():  # a refit that fails drops the old body
                    os.unlink(scan_dir / FIT_BODY_FILE)
            fmt.atomic_write_json(scan_dir / FIT_REPORT_FILE,
                                  _report(source, status, reason, rep, opts, time.perf_counter() - t0))
            return FitScanResult(source.scan_id, status, "; ".join(x for x in (note, reason) if x),
                                 time.perf_counter() - t0, rep)
    except ScanBusy as e:
        return FitScanResult(source.scan_id, "skipped", str(e))
    except Exception as e:  # one bad scan never stops the others
        from hcdata.render.run import _one_line

        return FitScanResult(source.scan_id, "failed", _one_line(e), time.perf_counter() - t0,
                             {"traceback": traceback.format_exc(limit=3)})


def _worker_init(size: int, gl_threads: int | None = None) -> None:
    global _RENDERER
    if gl_threads:
        os.environ["LP_NUM_THREADS"] = str(gl_threads)
    import torch

    torch.set_num_threads(1)
    from hcdata.render.raster_gl import FaceIdRenderer

    _RENDERER = FaceIdRenderer(size, size)


def _fit_task(args) -> FitScanResult:
    source, opts, force = args
    return fit_one(source, opts, force, _RENDERER)


def _died(args) -> FitScanResult:
    return FitScanResult(args[0].scan_id, "failed", "the worker process fitting it died (killed by the OS?)")


def fit_all(sources: list, opts: FitOptions, workers: int = 1, force: bool = False, on_result=None):
    """Fit every source (see fit_one); ``on_result(result, done, total)`` as results arrive."""
    from hcdata.render.pool import run_tasks

    tasks = [(s, opts, force) for s in sources]
    return run_tasks(_fit_task, tasks, workers, _worker_init, (opts.size,), _died,
                     lambda: _RENDERER.close(), on_result)[0]


def options_json(opts: FitOptions) -> dict:
    d = asdict(opts)
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in d.items()}
