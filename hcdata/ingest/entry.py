"""Ingest one capture frame into one renders entry (docs/format.md, docs/ingest.md).

The entry is normalized by its body (the body's bounding box into [-1, 1]^3, as a scan's own box
is for `hcdata render`), every camera with a photo gives up to three views (crop tiers), and the
body passes are drawn through the project's renderer on exactly the views' cameras. Written
into ``.tmp-<id>-<pid>`` and renamed into place, like a rendered scan.
"""
from __future__ import annotations

import os
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from hcdata import __version__, format as fmt
from hcdata.renders import Camera
from hcdata.scans import ScanError

from . import cameras as camio
from .crop import TierFrame, cut, frame_full, frame_joint
from .sources import CaptureFrame

CAPTURE_PASSES = fmt.CORE_PASSES + fmt.BODY_PASSES  # rgb, alpha, body_normal, body_depth, parts
# PNG writer threads per process (encoding releases the GIL): two beside a lone process, one per
# worker in a pool of one process per core (hcdata render measured the same; run.py sets it).
WRITER_THREADS = 2
MIN_MASK_SHARE = 0.05  # a view whose crop the mask covers less than this is left out
TIERS = (TierFrame("full", None), TierFrame("upper", "chest", 0.28), TierFrame("face", "head", 0.09))


@dataclass
class IngestOptions:
    size: int = 512
    tiers: tuple[str, ...] = ("full", "upper", "face")
    margin: float = 0.05  # full tier: fraction of the person's extent kept free on each side
    min_person: float = 0.5  # full tier: person's extent in photo pixels >= this × size
    body_models: Path | None = None

    def to_json(self) -> dict:
        return {"kind": "capture", "width": self.size, "height": self.size, "margin": self.margin,
                "min_person": self.min_person,
                "tiers": [{"name": t.name, "target": t.target or "mask", "half_height": t.half_height or None}
                          for t in TIERS if t.name in self.tiers]}


@dataclass
class PhotoView:
    camera: Camera
    rgb: np.ndarray
    alpha: np.ndarray


@dataclass
class EntryPlan:
    views: list[PhotoView] = field(default_factory=list)
    left_out: list[dict] = field(default_factory=list)
    crops: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)  # photos that do not fit their calibration


@lru_cache(maxsize=8)
def _cameras_cached(layout: str, root: str, stamp: tuple) -> dict[str, camio.SourceCamera]:
    r = Path(root)
    if layout == "mvhumannet":
        return camio.read_mvhumannet(r)
    return camio.read_easymocap(r / "intri.yml", r / "extri.yml")


def camera_files(frame: CaptureFrame) -> list[Path]:
    names = (("camera_intrinsics.json", "camera_extrinsics.json", "camera_scale.pkl")
             if frame.layout == "mvhumannet" else ("intri.yml", "extri.yml"))
    return [frame.root / n for n in names]


def load_cameras(frame: CaptureFrame) -> dict[str, camio.SourceCamera]:
    files = camera_files(frame)
    stamp = tuple((str(p), p.stat().st_mtime_ns, p.stat().st_size) if p.is_file() else (str(p),) for p in files)
    return _cameras_cached(frame.layout, str(frame.root), stamp)


def _read(path: Path, flags: int) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise ScanError(path, "missing or unreadable image")
    return img


def photo_camera(cam: camio.SourceCamera, width: int, height: int,
                 expected: tuple[int, int] | None = None) -> tuple[camio.SourceCamera | None, str]:
    """(the camera for the stored photo, "") or (None, why it does not fit the photo).

    With a calibrated size (MVHumanNet's sensor, EasyMocap's W_/H_) K is scaled to the photo
    when the aspect ratio agrees (MVHumanNet stores half size). Without one, K is taken to be
    for ``expected`` (the frame's most common photo size): a photo of another size is refused, as
    is one whose principal point falls outside it (K made for another size)."""
    if cam.width <= 0 or cam.height <= 0:
        if expected is not None and (width, height) != tuple(expected):
            return None, (f"photo is {width}×{height}, most photos of this frame are {expected[0]}×"
                          f"{expected[1]} and the calibration gives no size for this camera, so its K "
                          f"is taken to be for {expected[0]}×{expected[1]} (write W_{cam.name}/H_{cam.name} "
                          "into intri.yml if this camera's photos really are another size)")
        out = camio.SourceCamera(cam.name, cam.K, cam.w2c, width, height, cam.dist)
    elif abs(width / cam.width - height / cam.height) > 2.0 / min(cam.width, cam.height):
        return None, (f"photo is {width}×{height}, camera {cam.name} is calibrated for "
                      f"{cam.width}×{cam.height} (another aspect ratio)")
    else:
        out = cam if (width, height) == (cam.width, cam.height) else cam.resized(width, height)
    cx, cy = out.K[0, 2], out.K[1, 2]
    if not (0 < cx < width and 0 < cy < height):
        return None, (f"principal point ({cx:.1f}, {cy:.1f}) lies outside the {width}×{height} photo: "
                      "K is for another image size")
    return out, ""


def image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) as cv2.imread will decode it (EXIF rotation applied), from the header
    only; None when the header cannot be read (decoding then fails with its own message)."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            w, h = im.size
            turned = im.getexif().get(0x0112, 1) in (5, 6, 7, 8)
    except (OSError, ValueError, SyntaxError):  # PIL raises SyntaxError on some broken headers
        return None
    return (h, w) if turned else (w, h)


def majority_size(frame: CaptureFrame, cams: dict) -> tuple[int, int] | None:
    """The most common photo size of this frame among cameras whose calibration names no size,
    when no other size is as common (None: no such camera, or a tie)."""
    from collections import Counter

    sizes = Counter(image_size(p) for c, p in frame.photos.items()
                    if c in cams and (cams[c].width <= 0 or cams[c].height <= 0))
    sizes.pop(None, None)
    top = sizes.most_common(2)
    if not top or (len(top) == 2 and top[0][1] == top[1][1]):
        return None
    return top[0][0]


def undistort(img: np.ndarray, cam: camio.SourceCamera, interpolation: int) -> np.ndarray:
    """The photo as a pinhole camera with the same K would see it (no-op without distortion)."""
    if not cam.distorted:
        return img
    K_cv = cam.K.copy()
    K_cv[0, 2] -= 0.5
    K_cv[1, 2] -= 0.5  # back to OpenCV's integer pixel centres
    h, w = img.shape[:2]
    mx, my = cv2.initUndistortRectifyMap(K_cv, cam.dist, None, K_cv, (w, h), cv2.CV_32FC1)
    return cv2.remap(img, mx, my, interpolation)


def plan_views(frame: CaptureFrame, cams: dict, norm_center, norm_scale, joints_n, subject_h,
               opts: IngestOptions) -> EntryPlan:
    """Crop every camera's photo into its tier views; what is left out and why."""
    plan = EntryPlan()
    tiers = [t for t in TIERS if t.name in opts.tiers]
    for name in sorted(set(cams) - set(frame.photos)):
        plan.left_out.append({"camera": name, "tier": "*", "reason": "no photo for this frame"})
    expected = majority_size(frame, cams)
    for name in sorted(frame.photos):
        if name not in cams:
            plan.left_out.append({"camera": name, "tier": "*", "reason": "no calibration for this camera"})
            continue
        mpath = frame.masks.get(name)
        if mpath is None:
            plan.left_out.append({"camera": name, "tier": "*", "reason": "no mask for this photo"})
            continue
        photo = _read(frame.photos[name], cv2.IMREAD_COLOR)
        h, w = photo.shape[:2]
        cam, why = photo_camera(cams[name], w, h, expected)
        if cam is None:
            plan.left_out.append({"camera": name, "tier": "*", "reason": f"{frame.photos[name].name}: {why}"})
            plan.warnings.append(f"camera {name} left out: {frame.photos[name]}: {why}")
            continue
        mask = _read(mpath, cv2.IMREAD_GRAYSCALE)
        mh, mw = mask.shape
        if abs(mw / w - mh / h) > 2.0 / min(w, h, mw, mh):
            why = f"mask is {mw}×{mh}, its photo {w}×{h} (another aspect ratio)"
            plan.left_out.append({"camera": name, "tier": "*", "reason": f"{mpath.name}: {why}"})
            plan.warnings.append(f"camera {name} left out: {mpath}: {why}")
            continue
        if mask.shape != (h, w):  # the same aspect at another resolution: resampled to the photo
            mask = cv2.resize(mask, (w, h), interpolation=cv2.INTER_LINEAR)
        photo = undistort(photo, cam, cv2.INTER_LINEAR)
        mask = undistort(mask, cam, cv2.INTER_NEAREST)
        person = mask > 127
        w2c_n = camio.normalized_w2c(cam.w2c, norm_center, norm_scale)
        crops = {}
        for t in tiers:
            if t.target is None:
                crop, why = frame_full(person, opts.size, opts.margin, opts.min_person)
            else:
                crop, why = frame_joint(cam.K, w2c_n, joints_n[t.target], subject_h, t.half_height, w, h)
            if crop is None:
                plan.left_out.append({"camera": name, "tier": t.name, "reason": why})
                continue
            view = fmt.check_name("view name", f"{t.name}_{name}", frame.photos[name])
            K = crop.K(cam.K, opts.size)
            alpha = np.where(cut(mask, crop, opts.size) > 127, 255, 0).astype(np.uint8)
            if (alpha > 0).mean() < MIN_MASK_SHARE:
                plan.left_out.append({"camera": name, "tier": t.name, "reason": f"the mask covers under "
                                      f"{MIN_MASK_SHARE:.0%} of the crop (person not there, or the body fit off)"})
                continue
            rgb = cut(photo, crop, opts.size)[..., ::-1] * (alpha > 0)[..., None]  # background 0, as renders
            plan.views.append(PhotoView(Camera(view, t.name, K, w2c_n, opts.size, opts.size), rgb, alpha))
            crops[t.name] = crop.to_json()
        plan.crops[name] = {"photo": str(frame.photos[name]), "mask": str(mpath), "photo_size": [w, h],
                            "K_photo": cam.K.tolist(), "crops": crops}
    order = {t.name: i for i, t in enumerate(TIERS)}
    plan.views.sort(key=lambda v: (order[v.camera.tier], v.camera.name))  # tier-major, like the rig
    return plan


def subject_height(body) -> float:
    """The body's extent along its own up axis (pelvis -> head): captures' worlds need not be +Y up."""
    up = np.asarray(body.joints["head"], np.float64) - np.asarray(body.joints["pelvis"], np.float64)
    up /= max(float(np.linalg.norm(up)), 1e-12)
    return float(np.ptp(body.vertices @ up))


def load_entry_body(frame: CaptureFrame, opts: IngestOptions):
    from hcdata import body as body_mod

    return body_mod.load_body(frame.body_path, kind_hint=frame.body_kind, model_dir=opts.body_models)


def ingest_entry(frame: CaptureFrame, out_root: Path, opts: IngestOptions, renderer,
                 skip_done: bool = False) -> tuple[int | None, list[str]]:
    """Write ``out_root/<entry id>``; returns (the number of views, warnings), or (None, []) when
    ``skip_done`` and the entry is finished (checked under the entry's claim, so two runs never
    ingest it twice). Raises ScanError on bad input, ScanBusy while another run holds the claim."""
    from hcdata.render.guard import scan_claim
    from hcdata.render.run import is_done

    fmt.check_name("entry id", frame.scan_id, next(iter(frame.photos.values()), frame.root))
    out_root = Path(out_root)
    with scan_claim(out_root, frame.scan_id):  # makes out_root
        if skip_done and is_done(out_root, frame.scan_id):
            return None, []
        return _ingest_claimed(frame, out_root, opts, renderer)


def _ingest_claimed(frame: CaptureFrame, out_root: Path, opts: IngestOptions, renderer) -> tuple[int, list[str]]:
    from hcdata.render.guard import check_complete, dead_temps
    from hcdata.render.run import body_images, body_surface, normalization_for

    t0 = time.perf_counter()
    frame.check()
    cams = load_cameras(frame)
    body_src = load_entry_body(frame, opts)
    norm = normalization_for(body_src.vertices)
    body = body_src.transformed(norm.matrix)
    subject_h = subject_height(body)
    plan = plan_views(frame, cams, norm.center, norm.scale, body.joints, subject_h, opts)
    if not plan.views:
        told = [x for x in plan.left_out if x["reason"] != "no photo for this frame"] or plan.left_out
        why = "; ".join(sorted({f"{x['camera']}: {x['reason']}" for x in told})[:3])
        raise ScanError(frame.root, f"frame {frame.frame}: no usable view ({why})")
    surf = body_surface(body)
    for stale in dead_temps(out_root, frame.scan_id):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = out_root / f".tmp-{frame.scan_id}-{os.getpid()}"
    tmp.mkdir()
    try:
        renderer.set_mesh("body", surf.vertices, surf.faces, double_sided=False)
        with ThreadPoolExecutor(max_workers=WRITER_THREADS) as writer:
            pending = []
            on_mask = {}
            for v in plan.views:
                images = {"rgb": v.rgb, "alpha": v.alpha, **body_images(renderer, surf, v.camera)}
                if v.camera.tier == "full":
                    on = images["body_depth"] > 0
                    on_mask[v.camera.name] = float((on & (v.alpha > 0)).sum() / max(1, on.sum()))
                for p in CAPTURE_PASSES:
                    pending.append(writer.submit(fmt.write_png, fmt.pass_path(tmp, p, v.camera.name),
                                                 fmt.encode(p, images[p])))
                while len(pending) > 4 * len(CAPTURE_PASSES):
                    pending.pop(0).result()
            for fut in pending:
                fut.result()
        renderer.remove_mesh("body")
        np.savez(tmp / fmt.BODY_FILE, **body.to_npz_dict())
        meta = entry_meta(frame, opts, norm, plan, body, body_src, time.perf_counter() - t0, on_mask)
        check_complete(tmp, CAPTURE_PASSES, [v.camera.name for v in plan.views])
        fmt.atomic_write_json(tmp / fmt.META_FILE, meta)
        fmt.publish_dir(tmp, out_root / frame.scan_id)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return len(plan.views), meta["stats"]["warnings"]


# A fit is flagged misaligned when, in the median full view, less than this share of the body's
# pixels falls inside the person's mask (the capture's counterpart of the scan-to-body distance),
# or when any one full view falls under LOW_VIEW_ON_MASK (that camera or its photo does not match
# the calibration: a resized photo, a wrong K or R; the median alone hides one such view).
MISALIGNED_ON_MASK = 0.85
LOW_VIEW_ON_MASK = 0.5


def entry_meta(frame: CaptureFrame, opts: IngestOptions, norm, plan: EntryPlan, body, body_src, seconds,
               on_mask: dict[str, float]) -> dict:
    files = {str(p): fmt.sha256_file(p) for p in camera_files(frame)}
    shares = list(on_mask.values())
    med = float(np.median(shares)) if shares else None
    low = sorted(v for v, x in on_mask.items() if x < LOW_VIEW_ON_MASK)
    warnings = list(plan.warnings)
    if low:
        warnings.append(f"views {', '.join(low)}: under {LOW_VIEW_ON_MASK:.0%} of the body's pixels inside the "
                        f"mask ({', '.join(f'{on_mask[v]:.2f}' for v in low)}; median {med:.2f}): the photo, its K "
                        "or its pose does not match the calibration")
    return {
        "format": fmt.FORMAT_NAME, "version": fmt.FORMAT_VERSION, "scan_id": frame.scan_id,
        "passes": list(CAPTURE_PASSES), "normalization": norm.to_json(),
        "cameras": [v.camera.to_json() for v in plan.views], "rig": opts.to_json(),
        "source": {"layout": frame.layout, "root": str(frame.root), "frame": frame.frame,
                   "camera_files": files,
                   "body": {"kind": body.kind, "path": str(frame.body_path),
                            "sha256": fmt.sha256_file(frame.body_path)},
                   "gt_labels": None},
        "capture": {"cameras": plan.crops, "views_left_out": plan.left_out},
        "body": {"kind": body.kind, "topology": body.topology, "n_vertices": int(len(body.vertices)),
                 "scan_to_body": None,
                 "misaligned": bool(med is not None and (med < MISALIGNED_ON_MASK or bool(low))),
                 "body_on_mask": None if med is None else {"median": med, "min": float(min(shares)),
                                                           "views": on_mask, "low": low},
                 "joints": {k: np.asarray(v).tolist() for k, v in body.joints.items()}},
        "stats": {"n_views": len(plan.views), "n_left_out": len(plan.left_out), "render_s": round(seconds, 3),
                  "body_extent_source_units": float(np.ptp(body_src.vertices, axis=0).max()),
                  "warnings": warnings},
        "tool": {"name": "hcdata", "version": __version__},
    }
