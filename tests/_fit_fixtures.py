"""A licence-free stand-in SMPL on the real SMPL template (tests/data/body), for the fit tests:
skinning weights from the geometric part table (smoothed), joints at the part boundaries, a
small random shape space. Not the real SMPL: it only has to be a plausible articulated body."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hcdata.body import part_table, read_obj_vertices_faces
from hcdata.body.model import JOINT_TO_PART, SMPL_PARENTS, BodyModel

BODY = Path(__file__).resolve().parent / "data" / "body"


def smooth(values, faces, iters):
    from hcdata.synth.humans import _smooth

    return _smooth(values, faces, iters)


def template_smpl(seed: int = 0) -> dict:
    v, f = read_obj_vertices_faces(BODY / "human_man.obj")
    v = v - [0, v[:, 1].min() + 0.87, 0]  # centred near the pelvis like SMPL
    table = part_table("smpl")
    J = len(SMPL_PARENTS)
    first = {int(p): int(np.nonzero(JOINT_TO_PART["smpl"] == p)[0][0]) for p in np.unique(table)}
    W = np.zeros((len(v), J))
    W[np.arange(len(v)), [first[int(p)] for p in table]] = 1.0
    W = smooth(W, f, 2)
    W /= W.sum(1, keepdims=True)
    from scipy.spatial import cKDTree

    Jreg = np.zeros((J, len(v)))
    torso = table == JOINT_TO_PART["smpl"][0]
    for j in range(J):
        pj, pp = JOINT_TO_PART["smpl"][j], JOINT_TO_PART["smpl"][max(SMPL_PARENTS[j], 0)]
        mine = np.nonzero(table == pj)[0]
        sel = mine
        if pj != pp and j > 0:
            d, _ = cKDTree(v[table == pp]).query(v[mine])
            sel = mine[d < 0.03] if (d < 0.03).sum() >= 3 else mine
        elif j > 0 and pj == pp:
            sel = np.nonzero(torso)[0] if pj == JOINT_TO_PART["smpl"][0] else mine
        Jreg[j, sel] = 1.0 / len(sel)
    rng = np.random.default_rng(seed)
    sd = smooth(rng.normal(0, 0.01, (len(v), 3 * 10)), f, 6).reshape(len(v), 3, 10)
    return {"v_template": v, "f": f.astype(np.uint32), "shapedirs": sd,
            "posedirs": np.zeros((len(v), 3, 9 * (J - 1))), "J_regressor": Jreg, "weights": W,
            "kintree_table": np.stack([np.where(SMPL_PARENTS < 0, 2**32 - 1, SMPL_PARENTS),
                                       np.arange(J)]).astype(np.uint32)}


def body_model(d: dict) -> BodyModel:
    return BodyModel(kind="smpl", v_template=d["v_template"], faces=d["f"].astype(np.int64),
                     shapedirs=d["shapedirs"], posedirs=d["posedirs"], J_regressor=d["J_regressor"],
                     weights=d["weights"], parents=np.r_[-1, d["kintree_table"][0, 1:].astype(np.int64)])


def smpl_pose(name: str) -> np.ndarray:
    """24×3 axis-angle: T-pose template -> a_pose | arms_down | walking | seated."""
    from hcdata.body.model import SMPL_JOINTS

    p = np.zeros((24, 3))
    j = {n: i for i, n in enumerate(SMPL_JOINTS)}
    arm = {"a_pose": 0.8, "arms_down": 1.3, "walking": 1.25, "seated": 1.2}[name]
    p[j["left_shoulder"]] = [0, 0, -arm]
    p[j["right_shoulder"]] = [0, 0, arm]
    if name == "walking":
        p[j["left_hip"]] = [-0.45, 0, 0]
        p[j["right_hip"]] = [0.35, 0, 0]
        p[j["right_knee"]] = [0.5, 0, 0]
        p[j["left_elbow"]] = [0, -0.4, 0]
    if name == "seated":
        p[j["left_hip"]] = p[j["right_hip"]] = [-1.45, 0, 0]
        p[j["left_knee"]] = p[j["right_knee"]] = [1.45, 0, 0]
    return p
