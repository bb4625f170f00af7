"""Anny (PyPI ``anny``, Apache-2.0, NAVER LABS; MakeHuman-based, CC0 assets): the free default
body model of `hcdata fit`. Loaded lazily (torch + anny + roma), in the project's frame.

    m = AnnyModel.load()                   # first build ~2 min on 2 cores, then cached by anny
    verts, kps = m.forward(pose, shape)    # torch: V×3 metres, +Y up, facing +z; 17 COCO points

Anny's own frame is Z-up facing −Y (left at +X); ``TO_PROJECT`` turns it into ours. The model is
built by ``anny.Anny(skinning_method='lbs')`` (plain torch skinning, differentiable); anny caches
the build under $ANNY_CACHE_DIR (default ~/.cache/anny, ~0.8 GB). The part table for its
topology (hcdata/body/data/parts_anny.npy) comes from the bones: each vertex takes the Sapiens
part of its strongest skinning bone (tools/make_part_tables.py --anny), the rule the SMPL/SMPL-X
skinning tables follow.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from hcdata.classes import CLASS_ID

ANNY_VERSION = "0.6.2"
N_VERTICES = 13718
# Anny (x, y, z) -> ours (x, z, -y): Z-up facing -Y becomes Y-up facing +Z.
TO_PROJECT = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
PHENOTYPES = ("gender", "age", "muscle", "weight", "height", "proportions")
# Bones the fitter rotates (the rest keep their rest pose: toes, fingers, eyes).
POSE_BONES = ("spine05", "spine04", "spine03", "spine02", "spine01", "neck01", "neck02", "head") + tuple(
    f"{b}.{s}" for s in "LR" for b in ("clavicle", "shoulder01", "upperarm01", "lowerarm01", "wrist",
                                          "upperleg01", "lowerleg01", "foot"))


def bone_part(name: str) -> int:
    """Sapiens class id of the body segment a bone moves (same rule as SMPL's JOINT_TO_PART)."""
    side = "Left_" if name.endswith(".L") else "Right_" if name.endswith(".R") else ""
    base = name.split(".")[0]
    if base.startswith(("neck", "head", "eye", "jaw", "tongue")) or base in ("head",):
        return CLASS_ID["Face_Neck"]
    if not side or base.startswith(("root", "spine", "clavicle", "pelvis")):
        return CLASS_ID["Torso"]
    for prefix, part in (("upperleg", "Upper_Leg"), ("lowerleg", "Lower_Leg"), ("foot", "Foot"),
                         ("toe", "Foot"), ("shoulder", "Upper_Arm"), ("upperarm", "Upper_Arm"),
                         ("lowerarm", "Lower_Arm"), ("wrist", "Hand"), ("finger", "Hand"),
                         ("metacarpal", "Hand")):
        if base.startswith(prefix):
            return CLASS_ID[side + part]
    raise ValueError(f"anny bone {name!r} has no part rule")


@lru_cache(maxsize=1)
def _build():
    try:
        import anny
        import roma  # noqa: F401  (anny's rotations)
    except ImportError:
        from hcdata.body.body import BodyError

        raise BodyError("anny", f"the Anny body model needs `pip install anny=={ANNY_VERSION}` "
                                "(or pass --model smplx|smpl with --body-models DIR)") from None
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = anny.Anny(skinning_method="lbs")
    model.requires_grad_(False)
    kp = anny.KeypointsRegressor.coco(model)
    return model, kp


class AnnyModel:
    """Torch forward of Anny over the fitter's parameters (see hcdata/fit/fitter.py)."""

    topology = "anny"

    def __init__(self, model, regressor):
        import torch

        self.model, self.regressor = model, regressor
        self.dtype = torch.float64
        self.bones = list(model.bone_labels)
        self.pose_index = [self.bones.index(b) for b in POSE_BONES]
        self.n_pose = len(POSE_BONES)
        self.n_shape = len(PHENOTYPES)
        self.faces = model.get_triangular_faces().cpu().numpy().astype(np.int64)
        self._kp_index = [regressor.labels.index(n) for n in _coco()]
        self._to = torch.tensor(TO_PROJECT, dtype=self.dtype)
        self.version = ANNY_VERSION

    @classmethod
    def load(cls) -> "AnnyModel":
        return cls(*_build())

    def bone_weights(self) -> tuple[np.ndarray, np.ndarray]:
        """(V×k bone indices, V×k weights) of the skinning."""
        return (self.model.vertex_bone_indices.cpu().numpy(), self.model.vertex_bone_weights.cpu().numpy())

    def forward(self, pose, shape, vertices: bool = True):
        """pose: n_pose×3 axis-angle (bone-local); shape: n_shape logits (0 = Anny's average).
        Anny always skins every vertex (``vertices`` is accepted for the fitter's interface)."""
        import roma
        import torch

        J = len(self.bones)
        aa = torch.zeros(1, J, 3, dtype=self.dtype)
        aa = aa.index_put((torch.zeros(self.n_pose, dtype=torch.long), torch.tensor(self.pose_index)),
                          pose.to(self.dtype))
        R = roma.rotvec_to_rotmat(aa)
        T = torch.zeros(1, J, 4, 4, dtype=self.dtype)
        T[..., :3, :3] = R
        T[..., 3, 3] = 1.0
        ph = torch.sigmoid(shape.to(self.dtype))[None]
        out = self.model(pose_parameters=T, phenotype_kwargs=ph)
        kps = self.regressor(out)[0, self._kp_index]
        return out["vertices"][0] @ self._to.T, kps @ self._to.T


def _coco():
    from hcdata.fit.keypoints import COCO

    return COCO


def part_tables(model: AnnyModel) -> tuple[np.ndarray, np.ndarray]:
    """(parts, regions) per vertex from the skinning bones; regions as hcdata.body.REGION."""
    from hcdata.body.body import REGION

    idx, w = model.bone_weights()
    strongest = idx[np.arange(len(idx)), np.argmax(w, axis=1)]
    names = model.bones
    parts = np.array([bone_part(names[b]) for b in strongest], np.uint8)
    region_of = {"head": "head", "eye.L": "head", "eye.R": "head", "neck01": "neck", "neck02": "neck",
                 "neck03": "neck", "spine01": "chest", "spine02": "chest", "root": "pelvis",
                 "spine05": "pelvis", "pelvis.L": "pelvis", "pelvis.R": "pelvis"}
    regions = np.array([REGION[region_of.get(names[b], "other")] for b in strongest], np.uint8)
    return parts, regions
