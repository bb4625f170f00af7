"""The fitter (hcdata/fit/fitter.py) recovers known bodies: a stand-in SMPL on the real template
(tests/_fit_fixtures.py) posed arms down, walking and seated, placed with a random similarity;
fitted from its 17 keypoints (noisy) and its 'clothed' surface. The torch LBS the fitter runs is
first checked against the numpy one (hcdata.body.model.BodyModel.forward)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from _fit_fixtures import body_model, smpl_pose, template_smpl
from hcdata.fit.fitter import FitConfig, ScanSamples, fit_body, umeyama
from hcdata.fit.smpl_torch import SmplModel
from hcdata.render.shading import vertex_normals


@pytest.fixture(scope="module")
def models():
    bm = body_model(template_smpl())
    return bm, SmplModel(bm)


def test_torch_lbs_matches_numpy_lbs(models):
    bm, sm = models
    rng = np.random.default_rng(0)
    pose = rng.normal(0, 0.3, (24, 3))
    pose[0] = 0
    pose[22:] = 0
    beta = rng.normal(0, 1, 10)
    v_np, _ = bm.forward(beta, pose)
    v_t, _ = sm.forward(torch.tensor(pose[1:22]), torch.tensor(beta))
    assert np.abs(v_t.numpy() - v_np).max() < 1e-9


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(10, 3))
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec([0.3, -1.2, 0.4]).as_matrix()
    s, R2, t = umeyama(src, 0.7 * src @ R.T + [1, 2, 3])
    assert abs(s - 0.7) < 1e-9 and np.abs(R2 - R).max() < 1e-9 and np.abs(t - [1, 2, 3]).max() < 1e-9


def _placed(bm, sm, pose_name, seed):
    rng = np.random.default_rng(seed)
    from scipy.spatial.transform import Rotation

    beta = rng.normal(0, 1.0, 10)
    pose = smpl_pose(pose_name)
    with torch.no_grad():
        v, k = sm.forward(torch.tensor(pose[1:22]), torch.tensor(beta))
    R = Rotation.from_rotvec([0, rng.uniform(-np.pi, np.pi), 0]).as_matrix()
    s, t = 1 / 0.9, rng.uniform(-0.1, 0.1, 3)  # like the renderer's normalization (~1 / half height)
    f = lambda x: s * x.numpy() @ R.T + t  # noqa: E731
    return f(v), f(k), s


@pytest.mark.slow
@pytest.mark.parametrize("pose_name", ["arms_down", "walking", "seated"])
def test_fitter_recovers_a_known_body(models, pose_name):
    bm, sm = models
    v_true, k_true, s = _placed(bm, sm, pose_name, seed=3)
    rng = np.random.default_rng(4)
    k_obs = k_true + rng.normal(0, 0.01 * s, k_true.shape)  # 1 cm of triangulation noise
    # the "scan": the body with 1.5 cm of clothing on the torso and thighs, skin elsewhere
    n = vertex_normals(v_true, bm.faces)
    from hcdata.body import part_table
    from hcdata.classes import CLASS_ID as C

    parts = part_table("smpl")
    clothed = np.isin(parts, [C["Torso"], C["Left_Upper_Leg"], C["Right_Upper_Leg"]])
    scan_v = v_true + n * (0.015 * s * clothed)[:, None]
    fn = np.cross(scan_v[bm.faces[:, 1]] - scan_v[bm.faces[:, 0]], scan_v[bm.faces[:, 2]] - scan_v[bm.faces[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    skin = ~clothed[bm.faces].any(1)
    samples = ScanSamples.from_surface(scan_v, bm.faces, fn, skin, n=6000)
    cfg = FitConfig(kp_iters=600, surf_iters=50, n_body_points=1500)
    res = fit_body(sm, k_obs, np.ones(17), samples, cfg)
    err_mm = np.linalg.norm(res.vertices - v_true, axis=1) / s * 1000
    kp_mm = np.linalg.norm(res.keypoints - k_true, axis=1) / s * 1000
    # Bounds (mm on the 1.75 m template) at this test's short schedule; measured (2 busy cores):
    # mean vertex error 32-50 mm, keypoints below. The fit starts from the T-pose, placed on the
    # torso points: that start is several times worse.
    start = fit_body(sm, k_obs, np.ones(17), None, FitConfig(kp_iters=0, surf_iters=0))
    err0 = np.linalg.norm(start.vertices - v_true, axis=1).mean() / s * 1000
    assert np.mean(err_mm) < 60 and np.mean(err_mm) < 0.5 * err0, (pose_name, np.mean(err_mm), err0)
    assert np.mean(kp_mm) < 40, (pose_name, np.mean(kp_mm))
