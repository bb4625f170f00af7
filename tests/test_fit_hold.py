"""The keypoint stage holds the pose axes the keypoints barely see (hcdata/fit/fitter.py
``pose_hold``): their prior is raised by (weak_move / m)², m the farthest a 0.5 rad turn of the
axis moves a keypoint. Checked on a hand-made two-bone model (the chord a turned point travels,
2·r·sin(θ/2)) and on the stand-in SMPL (tests/_fit_fixtures.py) whose ankle keypoints, like
Anny's regressed ones, lean a little on the foot's vertices: with targets the legs cannot reach,
an unheld foot tips far to move its ankle keypoint; a held one stays near rest."""
from __future__ import annotations

import numpy as np
import torch

from hcdata.fit.fitter import FitConfig, fit_body, pose_hold


class _TwoBones:
    """Bone 0 turns keypoint A = (0, r, 0) about the origin; bone 1 (a 'foot') moves nothing;
    the other 15 keypoints sit at the origin."""
    n_pose, n_shape = 2, 1

    def __init__(self, r):
        self.r = r

    def forward(self, pose, shape, vertices=True):
        from hcdata.fit.rotation import rodrigues

        a = torch.tensor([0.0, self.r, 0.0], dtype=torch.float64)
        k = torch.zeros(17, 3, dtype=torch.float64)
        k[0] = rodrigues(pose[:1].to(torch.float64))[0] @ a
        return k, k


def test_pose_hold_factors_are_the_hand_computed_chords():
    r = 0.05
    m = _TwoBones(r)
    kp0 = m.forward(torch.zeros(2, 3), torch.zeros(1))[1]
    f = pose_hold(m, kp0, 0.1)
    chord = 2 * r * np.sin(0.25)  # A turned by 0.5 rad about x or z: 0.02474 m
    want = np.array([[(0.1 / chord) ** 2, 1e6, (0.1 / chord) ** 2],  # about y (A's own axis): A stays
                     [1e6, 1e6, 1e6]])
    assert np.allclose(f, want, rtol=1e-9), f
    assert abs(want[0, 0] - 16.34) < 0.01  # by hand: (0.1 / 0.024740)²
    far = pose_hold(_TwoBones(1.0), kp0 * 20, 0.1)  # a keypoint 1 m out moves 0.495 m: no hold
    assert np.allclose(far[0, [0, 2]], 1.0)


class _AnkleOnFoot:
    """The stand-in SMPL with each ankle keypoint 0.7·ankle joint + 0.3·its foot's vertex mean."""

    def __init__(self, sm, parts):
        from hcdata.classes import CLASS_ID
        from hcdata.fit.keypoints import COCO

        self.sm, self.n_pose, self.n_shape, self.faces = sm, sm.n_pose, sm.n_shape, sm.faces
        self.feet = [(COCO.index(f"{s}_ankle"), torch.as_tensor(np.nonzero(parts == CLASS_ID[f"{s.title()}_Foot"])[0]))
                     for s in ("left", "right")]

    def forward(self, pose, shape, vertices=True):
        v, k = self.sm.forward(pose, shape, vertices=True)
        k = k.clone()
        for i, sel in self.feet:
            k[i] = 0.7 * k[i] + 0.3 * v[sel].mean(0)
        return v, k


def test_keypoint_stage_leaves_the_feet_near_rest():
    from _fit_fixtures import body_model, template_smpl
    from hcdata.body import part_table
    from hcdata.body.model import SMPL_JOINTS
    from hcdata.fit.keypoints import COCO
    from hcdata.fit.smpl_torch import SmplModel

    model = _AnkleOnFoot(SmplModel(body_model(template_smpl())), part_table("smpl"))
    with torch.no_grad():
        _, k = model.forward(torch.zeros(21, 3, dtype=torch.float64), torch.zeros(10, dtype=torch.float64))
    k = k.numpy().copy()
    for n in ("left_ankle", "right_ankle"):  # 4 cm lower and 3 cm ahead: out of the legs' reach
        k[COCO.index(n)] += [0.0, -0.04, 0.03]
    feet = [SMPL_JOINTS.index(n) - 1 for n in ("left_ankle", "right_ankle")]
    tilt = {}
    for weak in (0.1, 0.0):  # 0.0: no hold (every factor 1), the fitter before the hold
        res = fit_body(model, k, np.ones(17), None, FitConfig(kp_iters=60, surf_iters=0, weak_move=weak))
        tilt[weak] = np.degrees(np.linalg.norm(np.array(res.params["pose"])[feet], axis=1)).max()
    # measured: held 1.8°, unheld 29° (kp_iters 150: 2.0° and 32°)
    assert tilt[0.1] < 8 and tilt[0.0] > 15, tilt
