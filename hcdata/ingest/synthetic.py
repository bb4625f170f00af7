"""Synthetic captures for the tests and the bench: a synthetic human (hcdata.synth) photographed
by a ring of calibrated cameras through the project's renderer, written in the MVHumanNet or the
EasyMocap layout (docs/ingest.md), with the ground truth to compare an ingest against.

    gt = write_capture(tmp / "cap", "multiview", n_cameras=6, photo_size=(320, 240))
"""
from __future__ import annotations

import pickle
from pathlib import Path

import cv2
import numpy as np

from hcdata import format as fmt, geometry
from hcdata.renders import Camera

BACKGROUND = (70, 90, 110)  # RGB of the studio wall


def _random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def capture_rig(n_cameras: int, width: int, height: int, center: np.ndarray, rng, cut_off: int | None = None,
                one_K: bool = False):
    """Cameras (ours, +Y-up world of the human) on a ring of radius ~3.2 m around ``center``;
    camera ``cut_off`` (index) stands 1 m away so that the person does not fit its photo.
    ``one_K``: every camera has the same intrinsics (MVHumanNet), else each its own."""
    cams = []
    f0 = 0.5 * height / np.tan(np.radians(22.0))
    for i in range(n_cameras):
        az = 2 * np.pi * i / n_cameras + rng.uniform(-0.1, 0.1)
        r = 1.0 if i == cut_off else rng.uniform(3.0, 3.4)
        eye = center + np.array([r * np.sin(az), rng.uniform(-0.3, 0.5), r * np.cos(az)])
        f = f0 if one_K else f0 * rng.uniform(0.9, 1.1)
        dc = np.zeros(2) if one_K else rng.uniform(-3, 3, 2)
        K = np.array([[f, 0, width / 2.0 + dc[0]], [0, f, height / 2.0 + dc[1]], [0, 0, 1.0]])
        cams.append(Camera(f"CC32871A{i:03d}", "photo", K, geometry.look_at(eye, center + rng.normal(0, 0.05, 3)),
                           width, height))
    return cams


def render_photos(scan_vertices, faces, colors, cams: list[Camera]) -> list[tuple[np.ndarray, np.ndarray]]:
    """(rgb on the studio background, mask) per camera, drawn by the project's renderer."""
    from hcdata.render import shading
    from hcdata.render.raster_gl import FaceIdRenderer

    surf = shading.Surface.from_arrays(scan_vertices, faces, vertex_colors=colors)
    out = []
    with FaceIdRenderer(cams[0].width, cams[0].height) as r:
        r.set_mesh("scan", surf.vertices, surf.faces, double_sided=True)
        for c in cams:
            ids = r.face_ids("scan", c.K, c.w2c, znear=0.05, zfar=50.0)
            hits = shading.intersect(surf, ids, c.K, c.w2c)
            rgb = np.empty((c.height, c.width, 3), np.uint8)
            rgb[:] = BACKGROUND
            rgb[hits.mask] = shading.albedo(surf, hits)
            out.append((rgb, (hits.mask * 255).astype(np.uint8)))
    return out


def _write_image(path: Path, rgb_or_gray: np.ndarray) -> None:
    img = rgb_or_gray[..., ::-1] if rgb_or_gray.ndim == 3 else rgb_or_gray
    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if path.suffix == ".jpg" else []
    ok, buf = cv2.imencode(path.suffix, np.ascontiguousarray(img), params)
    assert ok, path
    fmt.atomic_write_bytes(path, buf.tobytes())


def _obj(path: Path, v: np.ndarray, f: np.ndarray) -> None:
    lines = [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in v] + [f"f {a+1} {b+1} {c+1}" for a, b, c in f]
    fmt.atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())


def write_capture(root: Path, layout: str, n_cameras: int = 6, photo_size=(320, 240), seed: int = 0,
                  n_frames: int = 1, cut_off: int | None = None, jpg: bool = False) -> dict:
    """Write one synthetic capture folder; returns the ground truth: ``world`` (4×4 from the
    human's +Y-up metres to the capture's world, a random rigid motion), ``cameras`` (ours, at
    the stored photo size, capture world), ``frames`` [{scan_vertices, body_vertices}] (capture
    world), ``faces``, ``colors``, ``photos`` [(rgb, mask)] per frame and camera."""
    from hcdata.synth.humans import make_human

    root = Path(root)
    rng = np.random.default_rng(seed)
    W, H = photo_size
    world = np.eye(4)
    world[:3, :3], world[:3, 3] = _random_rotation(rng), rng.uniform(-1, 1, 3)
    frames, photos = [], []
    cams_h = None
    for k in range(n_frames):
        h = make_human(seed * 100 + k, template="smplx_neutral")
        scan_v, body_v = h["scan_vertices"] / h["units"], h["body_vertices"] / h["units"]
        if cams_h is None:
            cams_h = capture_rig(n_cameras, W, H, (body_v.min(0) + body_v.max(0)) / 2, rng, cut_off,
                                 one_K=layout == "mvhumannet")
        to_w = lambda p: geometry.transform_points(world, p)  # noqa: E731
        frames.append({"scan_vertices": to_w(scan_v), "body_vertices": to_w(body_v)})
        photos.append(render_photos(scan_v, h["faces"], h["colors"], cams_h))
    inv = geometry.invert_rigid(world)
    cams = [Camera(c.name, c.tier, c.K, c.w2c @ inv, c.width, c.height) for c in cams_h]
    ext = ".jpg" if jpg else ".png"
    if layout == "mvhumannet":
        _write_mvhumannet(root, cams, frames, photos, h["faces"], ext)
    elif layout == "multiview":
        _write_easymocap(root, cams, frames, photos, h["faces"], ext)
    else:
        raise ValueError(layout)
    return {"world": world, "cameras": cams, "frames": frames, "faces": h["faces"], "photos": photos}


def _write_mvhumannet(root, cams, frames, photos, faces, ext):
    # Full sensor 2448×2048 (camera_scale != 120/65); the stored photos are smaller: K scaled.
    scale = 100.0 / 65.0
    FW, FH = 2448, 2048
    W, H = cams[0].width, cams[0].height
    if abs(W / FW - H / FH) > 1e-9:
        raise ValueError(f"MVHumanNet photos keep the 2448×2048 aspect (got {W}×{H})")
    s = FW / W
    K_full = np.diag([s, s, 1.0]) @ cams[0].K
    K_src = K_full.copy()
    K_src[0, 2] -= 0.5
    K_src[1, 2] -= 0.5  # MVHumanNet: pixel centres at integers
    extr = {}
    for c in cams:
        if not np.allclose(np.diag([s, s, 1.0]) @ c.K, K_full):
            raise ValueError("MVHumanNet has one K for all cameras")
        extr[f"1_{c.name}.png"] = {"rotation": c.w2c[:3, :3].tolist(),
                                   "translation": (c.w2c[:3, 3] * 1000.0 / scale).tolist()}
    root.mkdir(parents=True, exist_ok=True)
    fmt.atomic_write_json(root / "camera_intrinsics.json", {"intrinsics": K_src.tolist(), "dist": []})
    fmt.atomic_write_json(root / "camera_extrinsics.json", extr)
    fmt.atomic_write_bytes(root / "camera_scale.pkl", pickle.dumps(scale))
    for k, fr in enumerate(frames):
        idx = 5 * (k + 1)
        for c, (rgb, mask) in zip(cams, photos[k]):
            _write_image(root / "images_lr" / c.name / f"{idx:04d}_img{ext}", rgb)
            _write_image(root / "fmask_lr" / c.name / f"{idx:04d}_img_fmask.png", mask)
        _obj(root / "smplx" / "smplx_mesh" / f"{k:06d}.obj", fr["body_vertices"], faces)


def _write_easymocap(root, cams, frames, photos, faces, ext):
    root.mkdir(parents=True, exist_ok=True)
    fi = cv2.FileStorage(str(root / "intri.yml"), cv2.FILE_STORAGE_WRITE)
    fe = cv2.FileStorage(str(root / "extri.yml"), cv2.FILE_STORAGE_WRITE)
    names = [c.name for c in cams]
    fi.write("names", names)
    fe.write("names", names)
    for c in cams:
        K_src = c.K.copy()
        K_src[0, 2] -= 0.5
        K_src[1, 2] -= 0.5  # OpenCV: pixel centres at integers
        fi.write(f"K_{c.name}", K_src)
        fi.write(f"dist_{c.name}", np.zeros((1, 5)))
        R = c.w2c[:3, :3]
        fe.write(f"R_{c.name}", cv2.Rodrigues(R)[0])
        fe.write(f"Rot_{c.name}", R)
        fe.write(f"T_{c.name}", c.w2c[:3, 3].reshape(3, 1))
    fi.release()
    fe.release()
    for k, fr in enumerate(frames):
        for c, (rgb, mask) in zip(cams, photos[k]):
            _write_image(root / "images" / c.name / f"{k:06d}{ext}", rgb)
            _write_image(root / "masks" / c.name / f"{k:06d}.png", mask)
        _obj(root / "smplx" / f"{k:06d}.obj", fr["body_vertices"], faces)
