"""The fit does not depend on how a scan is turned, scaled or placed (hcdata/fit/fitter.py fits in
a frame taken from the triangulated torso), and a refusal names the part that is off
(hcdata/fit/verdict.py). A bare stand-in SMPL body (tests/_fit_fixtures.py, nothing worn) is
turned every 45° about the vertical axis and by random similarities; each fit, mapped back, must
lie on the true body and on the other turns' fits."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from _fit_fixtures import BODY, body_model, smpl_pose, template_smpl
from hcdata.fit.fitter import FitConfig, ScanSamples, fit_body
from hcdata.fit.smpl_torch import SmplModel

CFG = FitConfig(kp_iters=100, surf_iters=10, n_body_points=500, n_scan_points=2000)


@pytest.fixture(scope="module")
def bare():
    bm = body_model(template_smpl())
    sm = SmplModel(bm)
    beta = np.random.default_rng(5).normal(0, 1.0, 10)
    pose = smpl_pose("walking")
    with torch.no_grad():
        v, k = sm.forward(torch.tensor(pose[1:22]), torch.tensor(beta))
    v, k = v.numpy(), k.numpy()
    k = k + np.random.default_rng(6).normal(0, 0.008, k.shape)  # triangulation noise
    fn = np.cross(v[bm.faces[:, 1]] - v[bm.faces[:, 0]], v[bm.faces[:, 2]] - v[bm.faces[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    samples = ScanSamples.from_surface(v, bm.faces, fn, None, n=CFG.n_scan_points)
    return sm, v, k, samples


def _fit_moved(sm, k, samples, R, s, t):
    """Fit the body turned by R, scaled by s, moved by t; return its vertices moved back."""
    move = lambda x: s * x @ R.T + t  # noqa: E731
    sc = ScanSamples(move(samples.points), samples.normals @ R.T, samples.skin)
    res = fit_body(sm, move(k), np.ones(17), sc, CFG)
    return (res.vertices - t) @ R / s


@pytest.mark.slow
def test_same_fit_for_every_turn_scale_and_offset(bare):
    sm, v_true, k, samples = bare
    rng = np.random.default_rng(7)
    moves = [(Rotation.from_rotvec([0, np.radians(a), 0]).as_matrix(), 1.0, np.zeros(3)) for a in range(0, 360, 45)]
    moves += [(Rotation.from_rotvec([0, rng.uniform(-np.pi, np.pi), 0]).as_matrix(), float(s), rng.uniform(-3, 3, 3))
              for s in (0.01, 25.0)]  # cm-ish and mm-ish units, far from the origin
    fits = [_fit_moved(sm, k, samples, *m) for m in moves]
    h = np.ptp(v_true[:, 1])
    to_mm = 1750.0 / h
    # against the truth: a bare body fitted from its own keypoints and surface (same topology,
    # vertex to vertex); at this test's short schedule measured 65 mm on every turn
    true_err = [np.linalg.norm(f - v_true, axis=1).mean() * to_mm for f in fits]
    start = fit_body(sm, k, np.ones(17), None, FitConfig(kp_iters=0, surf_iters=0))  # T-pose on the torso
    err0 = np.linalg.norm(start.vertices - v_true, axis=1).mean() * to_mm
    assert max(true_err) < 90 and max(true_err) < 0.6 * err0, (true_err, err0)
    # against each other: the turn, the scale and the offset change nothing (measured < 1e-6 mm)
    spread = [np.linalg.norm(f - fits[0], axis=1).mean() * to_mm for f in fits[1:]]
    assert max(spread) < 0.5, spread


def test_refusal_names_the_limb_and_the_part_off_the_body():
    from hcdata.body import body_from_vertices, part_table
    from hcdata.classes import CLASS_ID
    from hcdata.fit.verdict import far_scan_parts, limb_errors, refusal

    bm = body_model(template_smpl())
    body = body_from_vertices(bm.v_template, bm.faces, "mesh")
    parts = part_table("smpl")
    # the scan: the body plus a blob 0.3 m in front of its left hand (a held object)
    hand = bm.v_template[parts == CLASS_ID["Left_Hand"]].mean(0)
    blob = hand + [0, 0, 0.3] + np.random.default_rng(0).normal(0, 0.02, (500, 3))
    scan = np.concatenate([bm.v_template, blob])
    off = far_scan_parts(scan, body, limit=0.14)
    assert off[0][0] == "left hand" and abs(off[0][1] - 500 / len(scan)) < 0.01, off
    assert 0.15 < off[0][2] < 0.4  # the blob sits 0.3 m from the hand centre, nearer the fingers
    kp = {"left_wrist": 180.0, "left_elbow": 60.0, "right_knee": 95.0, "nose": 10.0}
    assert limb_errors(kp)[:2] == [("left forearm", 180.0), ("right thigh", 95.0)]
    why = refusal({"median": 0.01, "p95": 0.2}, {"median": 0.045, "p95": 0.14}, kp, off, 1000.0)
    assert why.startswith("fit rejected: scan-to-body p95 200 mm (limit 140) at 1.75 m")
    assert "left forearm keypoints 180 mm" in why and "right thigh keypoints 95 mm" in why
    assert "by the left hand" in why and "median" not in why


def test_rig_turns_with_the_person():
    """The second look (hcdata/fit/views.py): a skeleton turned by θ faces θ, and the rig turned
    by θ sees the turned scan exactly as the plain rig sees the scan facing +z."""
    from hcdata.body import read_obj_vertices_faces
    from hcdata.fit.keypoints import COCO
    from hcdata.fit.triangulate import Triangulation, facing_yaw
    from hcdata.fit.views import rig_cameras

    v, _ = read_obj_vertices_faces(BODY / "human_man.obj")  # T-pose, facing +z, left at +x
    v = (v - (v.min(0) + v.max(0)) / 2) / (np.ptp(v, 0).max() / 2)  # normalized like a scan
    kp = np.zeros((17, 3))
    for n, x in (("left_shoulder", [0.2, 0.5, 0]), ("right_shoulder", [-0.2, 0.5, 0]),
                 ("left_hip", [0.1, 0, 0]), ("right_hip", [-0.1, 0, 0])):
        kp[COCO.index(n)] = x
    for theta in (0.0, 45.0, -90.0, 135.0, 180.0):
        R = Rotation.from_rotvec([0, np.radians(theta), 0]).as_matrix()
        tri = Triangulation(kp @ R.T, np.ones(17, bool), np.full(17, 3), np.zeros(17))
        yaw = facing_yaw(tri)
        assert abs((yaw - theta + 180) % 360 - 180) < 1e-6, (theta, yaw)
        plain, turned = rig_cameras(v, 64), rig_cameras(v @ R.T, 64, yaw)
        for a, b in zip(plain, turned):
            pa = (a.K @ (a.w2c[:3, :3] @ v.T + a.w2c[:3, 3:])).T
            pb = (b.K @ (b.w2c[:3, :3] @ (v @ R.T).T + b.w2c[:3, 3:])).T
            assert np.abs(pa[:, :2] / pa[:, 2:] - pb[:, :2] / pb[:, 2:]).max() < 1e-6


@pytest.mark.slow
def test_surface_stage_that_drags_a_keypoint_is_rerun_holding_it():
    """A skin-coloured blob 25 cm beside the left knee (a held child) pulls the leg in the surface
    stage; the rerun with squared, stronger keypoints keeps the knee on its keypoint."""
    from hcdata.fit.keypoints import COCO

    bm = body_model(template_smpl())
    sm = SmplModel(bm)
    with torch.no_grad():
        v, k = sm.forward(torch.tensor(smpl_pose("walking")[1:22]), torch.zeros(10))
    v, k = v.numpy(), k.numpy()
    fn = np.cross(v[bm.faces[:, 1]] - v[bm.faces[:, 0]], v[bm.faces[:, 2]] - v[bm.faces[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    s = ScanSamples.from_surface(v, bm.faces, fn, None, n=2000)
    blob = k[COCO.index("left_knee")] + [0.25, 0.0, 0.1] + np.random.default_rng(0).normal(0, 0.03, (1500, 3))
    nb = (blob - blob.mean(0)) / np.linalg.norm(blob - blob.mean(0), axis=1, keepdims=True)
    scan = ScanSamples(np.r_[s.points, blob], np.r_[s.normals, nb], np.r_[np.zeros(2000, bool), np.ones(1500, bool)])
    cfg = FitConfig(kp_iters=100, surf_iters=40, n_body_points=500, skin_reach=1.0)
    res = fit_body(sm, k, np.ones(17), scan, cfg)
    worst = {st["stage"]: float(np.nanmax(st["kp_error"])) for st in res.trace}
    # measured: keypoint stage 0.085 m, surface 0.26 m (the knee), rerun 0.088 m
    assert worst["surface"] > 0.15, worst
    assert worst["surface, keypoints stronger"] < 0.12 and np.nanmax(res.kp_error) < 0.12, worst


def test_keypoint_stage_restarts_and_keeps_the_best_start():
    """A keypoint no start can reach (the right wrist 1 m off) makes the keypoint stage fail:
    it is rerun from the start turned 180°, 90°, −90° and the start with the lowest loss is kept."""
    from hcdata.fit.keypoints import COCO

    sm = SmplModel(body_model(template_smpl()))
    with torch.no_grad():
        _, k = sm.forward(torch.tensor(smpl_pose("arms_down")[1:22]), torch.zeros(10))
    k = k.numpy().copy()
    k[COCO.index("right_wrist")] += [0.0, 1.0, 0.0]
    res = fit_body(sm, k, np.ones(17), None, FitConfig(kp_iters=60, surf_iters=0))
    stages = [st["stage"] for st in res.trace]
    assert stages == [f"keypoints, start {a:+.0f} deg" for a in (0, 180, 90, -90)], stages
    losses = [st["loss"] for st in res.trace]
    assert res.losses["keypoints"] == min(losses)
    # the kept body is the one the kept start fitted: its keypoints are that stage's
    best = res.trace[int(np.argmin(losses))]["kp_error"]
    assert np.allclose(res.kp_error, best)
    assert np.nanmax(res.kp_error) > 0.5  # the wrist stays off: nothing can reach it
