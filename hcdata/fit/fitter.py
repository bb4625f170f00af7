"""Fit a parametric body (hcdata/body/anny.py, hcdata/fit/smpl_torch.py) to 3D keypoints, then
to the scan surface with a clothing-aware term.

    res = fit_body(model, keypoints, weights, ScanSamples.from_surface(surface, skin=...), FitConfig())
    res.vertices   # V×3 in the keypoints' frame (the scan's normalized frame)

Parameters: global rotation (axis-angle), translation, log scale, the model's bone rotations and
its shape. Stage 1 (keypoints): confidence-weighted squared distance of the model's 17 COCO
points to the triangulated ones (Geman-McClure robust), L2 pose and shape priors; the global
similarity starts from Umeyama on the torso points. Stage 2 (surface), correspondences refreshed
every ``corr_every`` steps: body points outside the scan (signed distance along the scan normal
> 0) cost ``w_out``·d², inside only ``w_in``·d² (clothes may stand off); scan points whose colour
says skin pull the nearest body point onto them (``w_skin``); the keypoint term stays on.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class FitConfig:
    kp_iters: int = 400
    surf_iters: int = 150
    lr: float = 0.02
    w_pose: float = 2e-5
    w_shape: float = 2e-4
    w_out: float = 20.0
    w_in: float = 0.5
    w_skin: float = 5.0
    w_kp_surf: float = 0.5
    robust: float = 0.05  # Geman-McClure scale for keypoints (normalized units)
    n_scan_points: int = 8000
    n_body_points: int = 4000
    corr_every: int = 10
    seed: int = 0


@dataclass
class ScanSamples:
    points: np.ndarray  # N×3
    normals: np.ndarray  # N×3 unit, outward
    skin: np.ndarray  # N bool

    @classmethod
    def from_surface(cls, vertices, faces, face_normals, skin_faces=None, n: int = 8000, seed: int = 0):
        rng = np.random.default_rng(seed)
        tri = np.asarray(vertices, np.float64)[faces]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        idx = rng.choice(len(faces), size=n, p=area / area.sum())
        r1, r2 = rng.random((2, n))
        s = np.sqrt(r1)
        w = np.stack([1 - s, s * (1 - r2), s * r2], 1)
        pts = np.einsum("nk,nkd->nd", w, tri[idx])
        skin = np.zeros(n, bool) if skin_faces is None else np.asarray(skin_faces, bool)[idx]
        return cls(pts, np.asarray(face_normals, np.float64)[idx], skin)


@dataclass
class FitResult:
    vertices: np.ndarray
    keypoints: np.ndarray
    kp_error: np.ndarray  # K distances to the targets (nan where no target)
    scale: float
    params: dict = field(default_factory=dict)
    losses: dict = field(default_factory=dict)


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) with dst ≈ s·R·src + t (least squares, Umeyama 1991)."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.diag([1.0, 1.0, d])
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / ((a ** 2).sum() / len(src)))
    return s, R, md - s * R @ ms


def _aa_from_matrix(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()


TORSO = ("left_shoulder", "right_shoulder", "left_hip", "right_hip")


def fit_body(model, keypoints: np.ndarray, weights: np.ndarray, scan: ScanSamples | None = None,
             cfg: FitConfig | None = None) -> FitResult:
    import torch
    from scipy.spatial import cKDTree

    from .keypoints import COCO
    from .rotation import rodrigues

    cfg = cfg or FitConfig()
    torch.manual_seed(cfg.seed)
    dt = torch.float64
    target = torch.as_tensor(np.nan_to_num(np.asarray(keypoints, np.float64)), dtype=dt)
    w = torch.as_tensor(np.where(np.isfinite(keypoints).all(1), weights, 0.0), dtype=dt)
    pose = torch.zeros(model.n_pose, 3, dtype=dt, requires_grad=True)
    shape = torch.zeros(model.n_shape, dtype=dt, requires_grad=True)
    with torch.no_grad():
        _, kp0 = model.forward(pose, shape)
    ti = [COCO.index(n) for n in TORSO]
    ok = [i for i in ti if w[i] > 0]
    if len(ok) < 3:
        raise ValueError("fewer than 3 torso keypoints: cannot place the body")
    s0, R0, t0 = umeyama(kp0.numpy()[ok], target.numpy()[ok])
    g_aa = torch.tensor(_aa_from_matrix(R0), dtype=dt, requires_grad=True)
    g_t = torch.tensor(t0, dtype=dt, requires_grad=True)
    g_ls = torch.tensor(np.log(max(s0, 1e-6)), dtype=dt, requires_grad=True)

    def posed(vertices=True):
        v, k = model.forward(pose, shape, vertices=vertices)
        R = rodrigues(g_aa[None])[0]
        s = torch.exp(g_ls)
        return s * v @ R.T + g_t, s * k @ R.T + g_t

    def kp_loss(k, scale=None):
        r2 = ((k - target) ** 2).sum(-1)
        rho = (cfg.robust if scale is None else scale) ** 2
        return (w * r2 * rho / (r2 + rho)).sum() / w.sum().clamp_min(1e-9)

    def prior():
        return cfg.w_pose * (pose ** 2).sum() + cfg.w_shape * (shape ** 2).sum()

    losses = {}
    # stage 1a: global similarity only; 1b: everything
    opt = torch.optim.Adam([g_aa, g_t, g_ls], lr=cfg.lr)
    for _ in range(40):
        opt.zero_grad()
        _, k = posed(False)
        loss = kp_loss(k)
        loss.backward()
        opt.step()
    opt = torch.optim.Adam([g_aa, g_t, g_ls, pose, shape], lr=cfg.lr)
    for it in range(cfg.kp_iters):
        opt.zero_grad()
        _, k = posed(False)
        # robust scale annealed from 1 (about the body's half height: far limbs still pull) down
        scale = cfg.robust * (1.0 / cfg.robust) ** max(0.0, 1.0 - 2.0 * it / max(cfg.kp_iters, 1))
        loss = kp_loss(k, scale) + prior()
        loss.backward()
        opt.step()
    with torch.no_grad():
        losses["keypoints"] = float(kp_loss(posed(False)[1]))

    if scan is not None and cfg.surf_iters > 0:
        rng = np.random.default_rng(cfg.seed)
        tree = cKDTree(scan.points)
        n_b = min(cfg.n_body_points, model_vertex_count(model))
        bsel = torch.as_tensor(rng.choice(model_vertex_count(model), n_b, replace=False))
        sp = torch.as_tensor(scan.points, dtype=dt)
        sn = torch.as_tensor(scan.normals, dtype=dt)
        skin_idx = np.nonzero(scan.skin)[0]
        skin_pts = sp[skin_idx]
        opt = torch.optim.Adam([g_aa, g_t, g_ls, pose, shape], lr=cfg.lr * 0.5)
        for it in range(cfg.surf_iters):
            opt.zero_grad()
            v, k = posed()
            vb = v[bsel]
            if it % cfg.corr_every == 0:
                with torch.no_grad():
                    _, nn = tree.query(vb.numpy(), k=1)
                    nn = torch.as_tensor(nn)
                    if len(skin_idx):
                        btree = cKDTree(v.numpy())
                        _, snn = btree.query(skin_pts.numpy(), k=1)
                        snn = torch.as_tensor(snn)
            d = ((vb - sp[nn]) * sn[nn]).sum(-1)
            surf = cfg.w_out * (torch.relu(d) ** 2).mean() + cfg.w_in * (torch.relu(-d) ** 2).mean()
            if len(skin_idx):
                surf = surf + cfg.w_skin * ((v[snn] - skin_pts) ** 2).sum(-1).mean()
            loss = surf + cfg.w_kp_surf * kp_loss(k) + prior()
            loss.backward()
            opt.step()
        losses["surface"] = float(surf.detach())
    with torch.no_grad():
        v, k = posed()
    err = np.linalg.norm(k.numpy() - np.asarray(keypoints), axis=1)
    err[~(np.asarray(weights) > 0)] = np.nan
    return FitResult(v.numpy(), k.numpy(), err, float(torch.exp(g_ls).detach()),
                     {"global_orient": g_aa.detach().numpy().tolist(), "transl": g_t.detach().numpy().tolist(),
                      "scale": float(torch.exp(g_ls).detach()), "pose": pose.detach().numpy().tolist(),
                      "shape": shape.detach().numpy().tolist()}, losses)


def model_vertex_count(model) -> int:
    import torch

    with torch.no_grad():
        v, _ = model.forward(torch.zeros(model.n_pose, 3), torch.zeros(model.n_shape))
    return len(v)
