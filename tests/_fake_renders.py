"""Write renders folders through hcdata.format, without the renderer (test fixtures, benchmarks).

Two styles:
- ``"blob"``: an ellipsoid-ish body drawn analytically (fast; tests use 32² images).
- ``"mesh"``: a point-splat z-buffer of a real body mesh (tests/data/body), with
  part labels and a noisy albedo: close enough to real renders for compression measurements.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from hcdata import format as fmt
from hcdata import geometry
from hcdata.renders import Camera, Normalization

TESTDATA_BODY = Path(__file__).resolve().parent / "data" / "body"  # CC BY 4.0, see its README.md


def _rng(scan_id: str, salt: str = "") -> np.random.Generator:
    return np.random.default_rng(int(hashlib.sha256((scan_id + salt).encode()).hexdigest()[:12], 16))


def make_cameras(n_views: int, size: int) -> list[Camera]:
    """A ring (full tier) plus a few upper/face views, like the rig's three tiers."""
    K = geometry.intrinsics(39.6, size, size)
    tiers = ["full"] * n_views
    n_face = n_views // 6
    n_upper = n_views // 6
    for i in range(n_face):
        tiers[-1 - i] = "face"
    for i in range(n_upper):
        tiers[-1 - n_face - i] = "upper"
    cams = []
    for i, tier in enumerate(tiers):
        az = 360.0 * i / n_views
        el = {"full": 0.0, "upper": 10.0, "face": 5.0}[tier]
        radius = {"full": 2.8, "upper": 1.8, "face": 1.0}[tier]
        target = {"full": (0, 0, 0), "upper": (0, 0.4, 0), "face": (0, 0.8, 0)}[tier]
        a, e = np.radians(az), np.radians(el)
        eye = np.array(target) + radius * np.array([np.sin(a) * np.cos(e), np.sin(e), np.cos(a) * np.cos(e)])
        cams.append(Camera(name=f"{tier}_{i:03d}", tier=tier, K=K, w2c=geometry.look_at(eye, target),
                           width=size, height=size, azimuth_deg=az, elevation_deg=el))
    return cams


def _blob_view(cam: Camera, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Ray-cast a unit-ish ellipsoid analytically: exact depth, normals, a few parts."""
    h, w = cam.height, cam.width
    dirs = geometry.pixel_rays(cam.K, w, h).reshape(-1, 3)
    c2w = geometry.invert_rigid(cam.w2c)
    o = c2w[:3, 3]
    d = dirs @ c2w[:3, :3].T
    axes = np.array([0.45, 0.95, 0.3])
    oo, dd = o / axes, d / axes
    a = (dd * dd).sum(1)
    b = 2 * (oo * dd).sum(1)
    c = (oo * oo).sum() - 1
    disc = b * b - 4 * a * c
    hit = disc > 0
    t = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0.0)  # t is camera z (rays have z=1)
    p = o + t[:, None] * d
    n = p / axes**2
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    depth = np.where(hit, t, 0.0).reshape(h, w)
    normal = np.where(hit[:, None], n, 0.0).reshape(h, w, 3)
    alpha = (hit * 255).astype(np.uint8).reshape(h, w)
    parts = np.full(h * w, 255, np.uint8)
    y = p[:, 1]
    parts[hit] = np.select([y[hit] > 0.6, y[hit] > 0.0, y[hit] > -0.5], [2, 22, 12], 7).astype(np.uint8)
    parts = parts.reshape(h, w)
    base = np.array([[200, 150, 120]], np.float64)
    rgb = np.where(hit[:, None], base + rng.normal(0, 8, (h * w, 3)), 0).reshape(h, w, 3)
    return {"rgb": np.clip(rgb, 0, 255).astype(np.uint8), "alpha": alpha, "depth": depth.astype(np.float32),
            "normal": normal.astype(np.float32), "body_normal": normal.astype(np.float32),
            "body_depth": depth.astype(np.float32), "parts": parts}


_MESH_CACHE: dict = {}


def _mesh_points(name: str, n_points: int):
    key = (name, n_points)
    if key not in _MESH_CACHE:
        import trimesh

        mesh = trimesh.load(TESTDATA_BODY / f"{name}.obj", force="mesh", process=False)
        v = mesh.vertices
        center = (v.min(0) + v.max(0)) / 2
        scale = 1.0 / (np.ptp(v, axis=0).max() / 2)
        mesh.vertices = (v - center) * scale
        pts, fi = trimesh.sample.sample_surface(mesh, n_points, seed=0)
        # Smooth (interpolated vertex) normals, as a renderer produces.
        bary = trimesh.triangles.points_to_barycentric(mesh.triangles[fi], pts)
        nrm = (mesh.vertex_normals[mesh.faces[fi]] * bary[:, :, None]).sum(1)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        x, y = pts[:, 0], pts[:, 1]
        # Coarse Sapiens-like parts from position: enough structure for realistic compression.
        side = x > 0
        parts = np.select(
            [y > 0.72, y > 0.62, (np.abs(x) > 0.28) & (y > 0.05), y > 0.0, y > -0.45, y > -0.9],
            [3, 2, np.where(side, 10, 19), 22, 12, np.where(side, 7, 16)],
            np.where(side, 8, 17)).astype(np.uint8)
        _MESH_CACHE[key] = (pts, nrm, parts, center, scale)
    return _MESH_CACHE[key]


def _mesh_view(cam: Camera, rng: np.random.Generator, name: str) -> dict[str, np.ndarray]:
    h, w = cam.height, cam.width
    pts, nrm, parts_v, _, _ = _mesh_points(name, max(200_000, 3 * h * w))
    R = cam.w2c[:3, :3]
    cam_n = nrm @ R.T
    front = cam_n[:, 2] < 0.2  # smooth normals: keep grazing samples, the z-buffer sorts it out
    uv, z = geometry.project(cam.K, cam.w2c, pts[front])
    ix, iy = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ok = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h) & (z > 0)
    ix, iy, z = ix[ok], iy[ok], z[ok]
    n_f, p_f = nrm[front][ok], parts_v[front][ok]
    order = np.argsort(-z)  # nearest last: fancy assignment keeps the last write
    flat = (iy * w + ix)[order]
    depth = np.zeros(h * w)
    normal = np.zeros((h * w, 3))
    parts = np.full(h * w, 255, np.uint8)
    depth[flat], normal[flat], parts[flat] = z[order], n_f[order], p_f[order]
    depth, normal, parts = depth.reshape(h, w), normal.reshape(h, w, 3), parts.reshape(h, w)
    hit = depth > 0
    palette = np.array([[60, 50, 45]] * 256, np.float64)
    palette[:28] = rng.uniform(40, 230, (28, 3))
    col = palette[parts] * (0.85 + 0.15 * np.sin(np.arange(w) / 3.0))[None, :, None]
    col += rng.normal(0, 6, col.shape)  # fabric-like texture noise
    rgb = np.where(hit[..., None], np.clip(col, 0, 255), 0).astype(np.uint8)
    return {"rgb": rgb, "alpha": (hit * 255).astype(np.uint8), "depth": depth.astype(np.float32),
            "normal": normal.astype(np.float32), "body_normal": normal.astype(np.float32),
            "body_depth": depth.astype(np.float32), "parts": parts}


def write_scan(root: Path, scan_id: str, *, size: int = 32, n_views: int = 6, n_labelled: int = 2,
               body: bool = True, style: str = "blob", mesh: str = "human_neutral",
               rig: dict | None = None) -> Path:
    """Write one complete scan folder ``root/scan_id`` (meta.json last, like the renderer)."""
    scan_dir = Path(root) / scan_id
    rng = _rng(scan_id)
    cams = make_cameras(n_views, size)
    # no triangles here, so no face_id pass
    passes = [p for p in fmt.DEFAULT_PASSES if p != "face_id" and (body or p not in fmt.BODY_PASSES)]
    labelled = [c.name for c in cams[:: max(1, n_views // max(n_labelled, 1))]][:n_labelled]
    for cam in cams:
        view = _blob_view(cam, rng) if style == "blob" else _mesh_view(cam, rng, mesh)
        for p in passes:
            fmt.write_png(fmt.pass_path(scan_dir, p, cam.name), fmt.encode(p, view[p]))
        if cam.name in labelled:
            lab = view["parts"].copy()
            lab[view["alpha"] == 0] = 0  # background is class 0 in labels
            fmt.write_png(fmt.label_path(scan_dir, cam.name), lab)
    if body:
        v = rng.normal(0, 0.3, (50, 3)).astype(np.float32)
        np.savez(scan_dir / fmt.BODY_FILE, vertices=v, faces=rng.integers(0, 50, (90, 3)).astype(np.int32),
                 parts=rng.integers(0, 28, 50).astype(np.uint8), kind=np.array("smplx"))
    norm = Normalization(center=rng.normal(0, 0.1, 3), scale=float(rng.uniform(0.9, 1.2)))
    meta = {
        "format": fmt.FORMAT_NAME, "version": fmt.FORMAT_VERSION, "scan_id": scan_id, "passes": passes,
        "normalization": norm.to_json(), "cameras": [c.to_json() for c in cams],
        "rig": rig if rig is not None else {"name": "test", "size": size, "n_views": n_views},
        "source": {"layout": "synthetic", "mesh": f"{scan_id}.obj", "mesh_sha256": "0" * 64,
                   "body": {"kind": "smplx" if body else "none", "path": None, "sha256": None}},
        "body": ({"kind": "smplx", "n_vertices": 50,
                  "scan_to_body": {"median": 0.0, "p95": 0.0, "max": 0.0}} if body else None),
        "stats": {"n_vertices": 0, "n_faces": 0, "textured": False, "render_s": 0.0},
        "tool": {"name": "hcdata-tests", "version": "0"},
    }
    fmt.atomic_write_json(scan_dir / fmt.META_FILE, meta)
    return scan_dir


def make_renders(root: Path, scan_ids, **kw) -> Path:
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    for sid in scan_ids:
        write_scan(root, sid, **kw)
    return root
