"""Fit a parametric body (hcdata/body/anny.py, hcdata/fit/smpl_torch.py) to 3D keypoints, then
to the scan surface with a clothing-aware term.

    res = fit_body(model, keypoints, weights, ScanSamples.from_surface(surface, skin=...), FitConfig())
    res.vertices   # V×3 in the keypoints' frame (the scan's normalized frame)
    res.trace      # per stage: name, loss, keypoint distances (input units)

Frame: everything is fitted in a canonical frame taken from the data, so the result does not
depend on how the scan is turned, scaled or placed: the similarity that puts the model's rest
shoulders and hips onto the triangulated ones (Umeyama) is undone on the keypoints and the scan
samples, the body then starts at identity there (facing the way the torso faces, at the model's
own scale, lengths in model metres) and the fitted body is mapped back at the end.

Parameters: global rotation (axis-angle), translation, log scale, the model's bone rotations and
its shape. Stage 1 (keypoints), coarse to fine: the global similarity alone, then everything on
plain squared distances (every keypoint pulls, however far), then Geman-McClure with its scale
annealed from ``robust_start`` down to ``robust`` (a wrong keypoint stops pulling; a right one
that is a few cm off still pulls fully); L2 pose and shape priors. The keypoints barely see some
pose axes (the feet and hands: COCO has no toe, heel or finger; the twist of a straight leg):
in this stage each bone axis's prior is raised by (``weak_move`` / m)², m the farthest a
0.5 rad turn of it moves a keypoint (``pose_hold``), so those axes stay near rest rather than
drift, and the surface stage sets them. (They drifted: a T-pose's legs came out twisted ±20°,
toes in, and the surface stage then spread one foot across both of the scan's feet.)
Several starts: when a keypoint is still more than ``retry_kp`` from its target after stage 1,
the stage is rerun from the start turned by each of ``starts`` (degrees about the torso's up
axis) and the start with the lowest keypoint loss is kept. Stage 2 (surface), correspondences refreshed every
``corr_every`` steps: body points outside the scan (signed distance along the scan normal > 0)
cost ``w_out``·d², inside only ``w_in``·d² (clothes may stand off); scan points whose colour says
skin pull the nearest body point onto them (``w_skin``) unless it is farther than
``skin_reach`` (a held child, a skin-coloured garment); the keypoint term stays on. When stage 2
drags a keypoint more than ``retry_kp`` away that stage 1 had fitted, it is rerun from stage 1
with the keypoint term ``retry_kp_gain`` times stronger and squared (a robust term would let go
of the very keypoint dragged away) and the run whose worst keypoint is closer is kept.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass, field

import numpy as np

from hcdata.geometry import sample_triangles


@dataclass
class FitConfig:
    kp_iters: int = 300
    surf_iters: int = 300
    lr: float = 0.02
    w_pose: float = 2e-5
    weak_move: float = 0.1  # keypoint stage: a pose axis moving keypoints less (m per 0.5 rad) is held harder
    w_shape: float = 2e-4
    w_out: float = 20.0
    w_in: float = 0.5
    w_skin: float = 5.0
    w_kp_surf: float = 0.5
    robust: float = 0.08  # final Geman-McClure scale for keypoints (model metres)
    robust_start: float = 1.0  # its scale when the robust phase starts (about the half height)
    l2_frac: float = 0.4  # share of kp_iters on plain squared distances before the robust phase
    skin_reach: float = 0.15  # skin points farther than this from the body do not pull (m)
    retry_kp: float = 0.1  # a keypoint this far (m) after a stage says the stage failed
    retry_kp_gain: float = 100.0
    starts: tuple = (180.0, 90.0, -90.0)  # further yaw starts (deg) when stage 1 fails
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
        idx, w = sample_triangles(vertices, faces, n, rng)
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
    trace: list = field(default_factory=list)  # [{stage, loss, kp_error (K, input units)}]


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


class _Body:
    """The fit's parameters in the canonical frame and the posed model."""

    def __init__(self, model, yaw_deg: float = 0.0, centre=None):
        import torch

        dt = torch.float64
        self.model = model
        self.pose = torch.zeros(model.n_pose, 3, dtype=dt, requires_grad=True)
        self.shape = torch.zeros(model.n_shape, dtype=dt, requires_grad=True)
        self.g_aa = torch.tensor([0.0, np.radians(yaw_deg), 0.0], dtype=dt, requires_grad=True)
        self.g_t = torch.zeros(3, dtype=dt, requires_grad=True)
        self.g_ls = torch.zeros((), dtype=dt, requires_grad=True)
        if yaw_deg and centre is not None:  # turn about the rest torso's centre, not the model's origin
            with torch.no_grad():
                self.g_t.copy_(centre - self._R() @ centre)

    def _R(self):
        from .rotation import rodrigues

        return rodrigues(self.g_aa[None])[0]

    def globals(self):
        return [self.g_aa, self.g_t, self.g_ls]

    def all(self):
        return [self.g_aa, self.g_t, self.g_ls, self.pose, self.shape]

    def posed(self, vertices=True):
        import torch

        v, k = self.model.forward(self.pose, self.shape, vertices=vertices)
        R, s = self._R(), torch.exp(self.g_ls)
        return s * v @ R.T + self.g_t, s * k @ R.T + self.g_t

    def state(self):
        return [p.detach().clone() for p in self.all()]

    def load(self, st):
        import torch

        with torch.no_grad():
            for p, q in zip(self.all(), st):
                p.copy_(q)


def fit_body(model, keypoints: np.ndarray, weights: np.ndarray, scan: ScanSamples | None = None,
             cfg: FitConfig | None = None) -> FitResult:
    import torch

    from .keypoints import COCO

    cfg = cfg or FitConfig()
    torch.manual_seed(cfg.seed)
    dt = torch.float64
    kp_in = np.asarray(keypoints, np.float64)
    wts = np.where(np.isfinite(kp_in).all(1), np.asarray(weights, np.float64), 0.0)
    with torch.no_grad():
        _, kp0 = model.forward(torch.zeros(model.n_pose, 3, dtype=dt), torch.zeros(model.n_shape, dtype=dt))
    ok = [COCO.index(n) for n in TORSO if wts[COCO.index(n)] > 0]
    if len(ok) < 3:
        raise ValueError("fewer than 3 torso keypoints: cannot place the body")
    # the canonical frame: x_c = R0ᵀ (x - t0) / s0 puts the rest torso where the target's is
    s0, R0, t0 = umeyama(kp0.numpy()[ok], kp_in[ok])
    to_c = lambda x: (np.asarray(x, np.float64) - t0) @ R0 / s0  # noqa: E731
    target = torch.as_tensor(np.nan_to_num(to_c(np.nan_to_num(kp_in))), dtype=dt)
    w = torch.as_tensor(wts, dtype=dt)
    centre = kp0[ok].mean(0)
    w_pose_kp = torch.as_tensor(cfg.w_pose * pose_hold(model, kp0, cfg.weak_move), dtype=dt)

    def kp_terms(k, scale):
        r2 = ((k - target) ** 2).sum(-1)
        if scale is None:
            return w * r2
        rho = scale ** 2
        return w * r2 * rho / (r2 + rho)

    def kp_loss(k, scale):
        return kp_terms(k, scale).sum() / w.sum().clamp_min(1e-9)

    def kp_dist(k):
        return torch.sqrt(((k - target) ** 2).sum(-1)).detach().numpy()

    def prior(b, w_pose=cfg.w_pose):
        return (w_pose * b.pose ** 2).sum() + cfg.w_shape * (b.shape ** 2).sum()

    def prior_kp(b):
        return prior(b, w_pose_kp)

    trace = []

    def note(stage, loss, k):
        trace.append({"stage": stage, "loss": float(loss), "kp_error": np.where(wts > 0, kp_dist(k) * s0, np.nan)})

    def worst(k):
        return float(np.max(np.where(wts > 0, kp_dist(k), 0.0)))

    n_l2 = int(round(cfg.l2_frac * cfg.kp_iters))
    n_rob = cfg.kp_iters - n_l2

    def stage1(yaw):
        b = _Body(model, yaw, centre)
        opt = torch.optim.Adam(b.globals(), lr=cfg.lr)
        for _ in range(40):
            opt.zero_grad()
            loss = kp_loss(b.posed(False)[1], None)
            loss.backward()
            opt.step()
        opt = torch.optim.Adam(b.all(), lr=cfg.lr)
        for it in range(cfg.kp_iters):
            opt.zero_grad()
            _, k = b.posed(False)
            if it < n_l2:
                scale = None
            else:  # annealed geometrically over the first half of the robust phase, then held
                f = min(1.0, 2.0 * (it - n_l2) / max(n_rob, 1))
                scale = cfg.robust_start * (cfg.robust / cfg.robust_start) ** f
            loss = kp_loss(k, scale) + prior_kp(b)
            loss.backward()
            opt.step()
        with torch.no_grad():
            k = b.posed(False)[1]
            final = float(kp_loss(k, cfg.robust) + prior_kp(b))
        note(f"keypoints, start {yaw:+.0f} deg", final, k)
        return b, final, worst(k)

    b, best_loss, best_worst = stage1(0.0)
    for yaw in cfg.starts:
        if best_worst <= cfg.retry_kp:
            break
        b2, l2, w2 = stage1(float(yaw))
        if l2 < best_loss:
            b, best_loss, best_worst = b2, l2, w2
    losses = {"keypoints": best_loss}
    kp1_worst = best_worst

    if scan is not None and cfg.surf_iters > 0:
        start = b.state()
        surf, k = _surface_stage(b, cfg, to_c, R0, scan, kp_loss, prior, cfg.w_kp_surf, cfg.robust)
        note("surface", surf, k)
        if worst(k) > cfg.retry_kp and worst(k) > 1.5 * kp1_worst:
            first, first_surf = b.state(), surf
            b.load(start)
            surf2, k2 = _surface_stage(b, cfg, to_c, R0, scan, kp_loss, prior, cfg.w_kp_surf * cfg.retry_kp_gain,
                                        None)
            note("surface, keypoints stronger", surf2, k2)
            if worst(k2) < worst(k):
                surf = surf2
            else:
                b.load(first)
                surf = first_surf
        losses["surface"] = float(surf)
    with torch.no_grad():
        v, k = b.posed()
        Rg, sg = b._R().numpy(), float(torch.exp(b.g_ls))
    back = lambda x: s0 * np.asarray(x) @ R0.T + t0  # noqa: E731
    v, k = back(v.numpy()), back(k.numpy())
    err = np.linalg.norm(k - kp_in, axis=1)
    err[~(wts > 0)] = np.nan
    R = R0 @ Rg
    scale = s0 * sg
    transl = s0 * R0 @ b.g_t.detach().numpy() + t0
    return FitResult(v, k, err, float(scale),
                     {"global_orient": _aa_from_matrix(R).tolist(), "transl": transl.tolist(),
                      "scale": float(scale), "pose": b.pose.detach().numpy().tolist(),
                      "shape": b.shape.detach().numpy().tolist()}, losses, trace)


def _surface_stage(b: _Body, cfg: FitConfig, to_c, R0: np.ndarray, scan: ScanSamples, kp_loss, prior, w_kp: float,
                   kp_scale):
    """Stage 2 (module doc) on ``b`` in place: (last surface loss, keypoints). ``kp_scale``: the
    keypoint term's Geman-McClure scale (None: squared distances, a far keypoint still pulls)."""
    import torch
    from scipy.spatial import cKDTree

    dt = torch.float64
    rng = np.random.default_rng(cfg.seed)
    pts = to_c(scan.points)
    tree = cKDTree(pts)
    nv = model_vertex_count(b.model)
    bsel = torch.as_tensor(rng.choice(nv, min(cfg.n_body_points, nv), replace=False))
    sp = torch.as_tensor(pts, dtype=dt)
    sn = torch.as_tensor(np.asarray(scan.normals, np.float64) @ R0, dtype=dt)
    skin_idx = np.nonzero(scan.skin)[0]
    skin_pts = sp[skin_idx]
    reach = cfg.skin_reach
    opt = torch.optim.Adam(b.all(), lr=cfg.lr * 0.5)
    surf = torch.zeros((), dtype=dt)
    for it in range(cfg.surf_iters):
        opt.zero_grad()
        v, k = b.posed()
        vb = v[bsel]
        if it % cfg.corr_every == 0:
            with torch.no_grad():
                _, nn = tree.query(vb.numpy(), k=1)
                nn = torch.as_tensor(nn)
                if len(skin_idx):
                    dsk, snn = cKDTree(v.numpy()).query(skin_pts.numpy(), k=1)
                    near = torch.as_tensor(dsk < reach)
                    snn = torch.as_tensor(snn)
        d = ((vb - sp[nn]) * sn[nn]).sum(-1)
        surf = cfg.w_out * (torch.relu(d) ** 2).mean() + cfg.w_in * (torch.relu(-d) ** 2).mean()
        if len(skin_idx) and bool(near.any()):
            surf = surf + cfg.w_skin * (((v[snn] - skin_pts) ** 2).sum(-1) * near).sum() / len(skin_idx)
        loss = surf + w_kp * kp_loss(k, kp_scale) + prior(b)
        loss.backward()
        opt.step()
    with torch.no_grad():
        k = b.posed(False)[1]
    return float(surf.detach()), k


def pose_hold(model, kp0, move_ref: float, turn: float = 0.5) -> np.ndarray:
    """n_pose×3 factors on the keypoint stage's pose prior: max(1, (move_ref / m)²), where m is
    the farthest any keypoint moves when that one bone axis turns by ``turn`` rad from the rest
    pose (``kp0``: the rest keypoints), at most 10⁶ (an axis no keypoint sees). Cached per model."""
    import torch

    dt = torch.float64
    cache = _HOLD.setdefault(model, {})
    if (move_ref, turn) not in cache:
        move = np.zeros((model.n_pose, 3))
        with torch.no_grad():
            for j in range(model.n_pose):
                for ax in range(3):
                    pose = torch.zeros(model.n_pose, 3, dtype=dt)
                    pose[j, ax] = turn
                    _, k = model.forward(pose, torch.zeros(model.n_shape, dtype=dt), vertices=False)
                    move[j, ax] = float(torch.sqrt(((k - kp0) ** 2).sum(-1).max()))
        cache[move_ref, turn] = np.maximum(1.0, np.minimum(move_ref / np.maximum(move, 1e-12), 1e3) ** 2)
    return cache[move_ref, turn]


_HOLD = weakref.WeakKeyDictionary()  # model -> {(move_ref, turn): factors}


def model_vertex_count(model) -> int:
    import torch

    with torch.no_grad():
        v, _ = model.forward(torch.zeros(model.n_pose, 3), torch.zeros(model.n_shape))
    return len(v)
