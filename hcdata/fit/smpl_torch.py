"""SMPL / SMPL-X (the user's model files, hcdata.body.model.BodyModel) as a torch forward for the
fitter: the same LBS as BodyModel.forward (tests check one against the other).

    m = SmplModel(BodyModel.load(path))
    verts, kps = m.forward(pose, shape)   # pose: 21 body joints × 3 (root is the fit's global)
"""
from __future__ import annotations

import numpy as np

# COCO keypoints: body joints by name, face points by vertex (the usual SMPL / SMPL-X picks).
_JOINT_KP = {"left_shoulder": "left_shoulder", "right_shoulder": "right_shoulder",
             "left_elbow": "left_elbow", "right_elbow": "right_elbow", "left_wrist": "left_wrist",
             "right_wrist": "right_wrist", "left_hip": "left_hip", "right_hip": "right_hip",
             "left_knee": "left_knee", "right_knee": "right_knee", "left_ankle": "left_ankle",
             "right_ankle": "right_ankle"}
FACE_VERTICES = {"smpl": {"nose": 332, "left_eye": 2800, "right_eye": 6260, "left_ear": 583, "right_ear": 4071},
                 "smplx": {"nose": 9120, "left_eye": 9448, "right_eye": 9929, "left_ear": 6, "right_ear": 616}}
N_BODY = 21  # SMPL joints 1..21 (SMPL's hand joints 22, 23 and SMPL-X's face/fingers stay at rest)


class SmplModel:
    def __init__(self, body_model):
        import torch

        from hcdata.fit.keypoints import COCO

        bm = body_model
        self.topology = bm.kind
        self.version = "smpl-lbs"
        self.dtype = torch.float64
        t = lambda a: torch.as_tensor(np.asarray(a, np.float64))  # noqa: E731
        self.v_template, self.shapedirs = t(bm.v_template), t(bm.shapedirs[:, :, :10])
        self.posedirs = t(bm.posedirs.reshape(len(bm.v_template) * 3, -1))
        self.J_regressor, self.weights = t(bm.J_regressor), t(bm.weights)
        self.parents = [int(p) for p in bm.parents]
        self.faces = np.asarray(bm.faces, np.int64)
        self.n_pose, self.n_shape = N_BODY, int(self.shapedirs.shape[2])
        names = list(bm.joint_names)
        face = FACE_VERTICES[bm.kind]
        self._kp = [("v", face[n]) if n in face else ("j", names.index(_JOINT_KP[n])) for n in COCO]
        self._kp_vertices = sorted({i for k, i in self._kp if k == "v"})

    def forward(self, pose, shape, vertices: bool = True):
        """-> (V×3 vertices, 17×3 COCO keypoints); ``vertices=False`` skins only the keypoints'
        vertices (the first rows of the returned array), for the keypoint stage."""
        import torch

        from hcdata.fit.rotation import rodrigues

        J = len(self.parents)
        full = torch.zeros(J, 3, dtype=self.dtype)
        full = torch.cat([full[:1], pose.to(self.dtype), full[1 + self.n_pose:]], 0)
        v = self.v_template + self.shapedirs @ shape.to(self.dtype)
        Jt = self.J_regressor @ v
        R = rodrigues(full)
        feat = (R[1:] - torch.eye(3, dtype=self.dtype)).reshape(-1)
        v = v + (self.posedirs @ feat).reshape(-1, 3)
        G = [None] * J
        for j in range(J):
            p = self.parents[j]
            off = Jt[j] - (Jt[p] if p >= 0 else 0.0)
            L = torch.cat([torch.cat([R[j], off[:, None]], 1),
                           torch.tensor([[0, 0, 0, 1.0]], dtype=self.dtype)], 0)
            G[j] = L if p < 0 else G[p] @ L
        G = torch.stack(G)
        joints = G[:, :3, 3]
        Gr = torch.cat([G[:, :3, :3], (G[:, :3, 3] - torch.einsum("jab,jb->ja", G[:, :3, :3], Jt))[..., None]], 2)
        sel = slice(None) if vertices else self._kp_vertices
        T = torch.einsum("vj,jab->vab", self.weights[sel], Gr)
        verts = torch.einsum("vab,vb->va", T[:, :, :3], v[sel]) + T[:, :, 3]
        at = (lambda i: i) if vertices else self._kp_vertices.index  # noqa: E731
        kps = torch.stack([verts[at(i)] if k == "v" else joints[i] for k, i in self._kp])
        return verts, kps
