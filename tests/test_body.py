"""Body prior: mesh-only bodies (shipped part tables), parametric LBS, safe unpickling, alignment."""
from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import trimesh

from hcdata.body import (AIM_JOINTS, BODY_CLASSES, BodyError, load_body, load_body_mesh,
                         part_table, read_obj_vertices_faces, region_table, scan_to_body_distance)
from hcdata.classes import CLASS_ID, CLASS_NAMES
from hcdata.renders import Normalization

BODY = Path(__file__).resolve().parent / "data" / "body"  # CC BY 4.0, see its README.md
MESHES = {"human_man.obj": "smpl", "human_woman.obj": "smpl", "human_neutral.obj": "smplx"}


def _bbox_normalization(v: np.ndarray) -> Normalization:
    lo, hi = v.min(0), v.max(0)
    return Normalization(center=(lo + hi) / 2, scale=2.0 / (hi - lo).max())


# ----------------------------------------------------------------------------- mesh bodies

@pytest.mark.parametrize("name,topo", sorted(MESHES.items()))
def test_test_meshes_load_with_plausible_parts(name, topo):
    b = load_body_mesh(BODY / name)
    assert b.kind == "mesh" and b.topology == topo
    assert b.vertices.shape == ({"smpl": 6890, "smplx": 10475}[topo], 3)
    assert b.parts.dtype == np.uint8 and len(b.parts) == len(b.vertices)
    assert set(np.unique(b.parts)) == set(BODY_CLASSES)  # all 14 body classes, nothing else
    v, p = b.vertices, b.parts
    for side, sign in (("Left", 1), ("Right", -1)):  # subject faces +z: their left is +x
        for part in ("Hand", "Lower_Arm", "Upper_Arm", "Foot", "Upper_Leg"):
            xs = v[p == CLASS_ID[f"{side}_{part}"], 0]
            # Thighs touch at the midline (the woman's cross it by a few mm): allow 1 cm.
            assert (sign * xs > -0.01).mean() > 0.98 and sign * np.median(xs) > 0.05, (side, part)
    head_y = v[p == CLASS_ID["Face_Neck"], 1]
    assert np.median(head_y) > np.percentile(v[p != CLASS_ID["Face_Neck"], 1], 99)
    assert v[p == CLASS_ID["Left_Foot"], 1].max() < v[p == CLASS_ID["Left_Lower_Leg"], 1].mean()
    # Hands are the outermost arm segment, upper arms the innermost.
    assert (np.abs(v[p == CLASS_ID["Left_Hand"], 0]).min()
            > np.abs(v[p == CLASS_ID["Left_Lower_Arm"], 0]).mean()
            > np.abs(v[p == CLASS_ID["Left_Upper_Arm"], 0]).mean())
    j = b.joints
    assert set(AIM_JOINTS) <= set(j)
    assert j["pelvis"][1] < j["chest"][1] < j["neck"][1] < j["head"][1]
    assert all(abs(j[k][0]) < 0.03 for k in AIM_JOINTS)  # on the midline
    assert 0.45 < j["pelvis"][1] / v[:, 1].max() < 0.65
    assert j["head"][1] > 0.9 * v[:, 1].max()


def test_obj_vertex_order_kept_for_smplx():
    # trimesh splits this file on UV seams into 11437 vertices; the body loader must not.
    assert len(trimesh.load(BODY / "human_neutral.obj", process=False).vertices) != 10475
    v, f = read_obj_vertices_faces(BODY / "human_neutral.obj")
    assert v.shape == (10475, 3) and f.max() == 10474
    first = next(ln for ln in open(BODY / "human_neutral.obj") if ln.startswith("v "))
    np.testing.assert_allclose(v[0], [float(t) for t in first.split()[1:4]])


def test_tables_shapes():
    assert part_table("smpl").shape == (6890,) and part_table("smplx").shape == (10475,)
    for t in ("smpl", "smplx"):
        assert part_table(t).dtype == np.uint8 and set(np.unique(region_table(t))) == {0, 1, 2, 3, 4}


def test_left_right_mirror_consistency():
    """Mirroring the template in x maps (almost) every Left_ label onto a Right_ label."""
    from hcdata.classes import FLIP_LR
    from scipy.spatial import cKDTree

    b = load_body_mesh(BODY / "human_man.obj")
    mirrored = b.vertices * [-1, 1, 1]
    _, idx = cKDTree(b.vertices).query(mirrored)
    agree = FLIP_LR[b.parts[idx]] == b.parts
    assert agree.mean() > 0.97


def test_posed_body_mesh_joints_follow_the_pose(tmp_path):
    """Rotate the whole body 90° about y and move it: joints move with it (centroid joints)."""
    v, f = read_obj_vertices_faces(BODY / "human_man.obj")
    R = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float)
    t = np.array([3.0, -1.0, 0.5])
    p = tmp_path / "posed.ply"
    trimesh.Trimesh(v @ R.T + t, f, process=False).export(p)
    a, b = load_body_mesh(BODY / "human_man.obj"), load_body_mesh(p)
    np.testing.assert_array_equal(a.parts, b.parts)
    for k in AIM_JOINTS:
        np.testing.assert_allclose(b.joints[k], R @ a.joints[k] + t, atol=1e-5)


def test_units_cm_and_m_give_the_same_normalized_body(tmp_path):
    v, f = read_obj_vertices_faces(BODY / "human_woman.obj")
    lines = [f"v {x:.4f} {y:.4f} {z:.4f}" for x, y, z in v * 100.0]
    lines += [f"f {a} {b} {c}" for a, b, c in f + 1]
    (tmp_path / "cm.obj").write_text("\n".join(lines) + "\n")
    m, cm = load_body_mesh(BODY / "human_woman.obj"), load_body_mesh(tmp_path / "cm.obj")
    nm, ncm = (b.transformed(_bbox_normalization(b.vertices).matrix) for b in (m, cm))
    np.testing.assert_allclose(nm.vertices, ncm.vertices, atol=1e-5)
    np.testing.assert_array_equal(nm.parts, ncm.parts)
    for k in AIM_JOINTS:
        np.testing.assert_allclose(nm.joints[k], ncm.joints[k], atol=1e-5)
    assert np.abs(nm.vertices).max() == pytest.approx(1.0)
    assert cm.size == pytest.approx(100 * m.size, rel=1e-4)


def test_wrong_vertex_count_is_an_error(tmp_path):
    v, f = read_obj_vertices_faces(BODY / "human_man.obj")
    keep = f.max(1) < 6000
    p = tmp_path / "cut.ply"
    trimesh.Trimesh(v[:6000], f[keep], process=False).export(p)
    with pytest.raises(BodyError) as e:
        load_body_mesh(p)
    msg = str(e.value)
    assert str(p) in msg and "6000" in msg and "\n" not in msg


def test_missing_body_file(tmp_path):
    with pytest.raises(BodyError):
        load_body(tmp_path / "nope.obj")


def test_params_without_model_dir_is_a_clear_error(tmp_path):
    p = tmp_path / "smplx_param.pkl"
    p.write_bytes(pickle.dumps({"betas": np.zeros((1, 10))}))
    with pytest.raises(BodyError, match="--body-models"):
        load_body(p, kind_hint="smplx")


def test_body_npz_dict():
    d = load_body_mesh(BODY / "human_man.obj").to_npz_dict()
    assert d["vertices"].dtype == np.float32 and d["faces"].dtype == np.int32
    assert d["parts"].dtype == np.uint8 and str(d["kind"]) == "mesh"


# ----------------------------------------------------------------------------- alignment

def test_scan_to_body_distance_and_misaligned_flag():
    b = load_body_mesh(BODY / "human_man.obj")
    # A "scan" = the body surface pushed out by 1 cm along the vertex normals.
    n = trimesh.Trimesh(b.vertices, b.faces, process=False).vertex_normals
    scan = b.vertices + 0.01 * n
    d = scan_to_body_distance(scan, b)
    assert 0.006 < d["median"] < 0.013 and d["p95"] < 0.02 and not d["misaligned"]
    for shift in ([0, 0, 0.15], [0, 0.15, 0]):  # a fit 15 cm behind / below the scan
        shifted = scan_to_body_distance(scan + shift, b)
        assert shifted["misaligned"] and shifted["median"] > 0.05, shift
    # Units: the same in cm scales the distances, not the flag.
    bcm = b.transformed(np.diag([100.0, 100, 100, 1]))
    dcm = scan_to_body_distance(scan * 100, bcm)
    assert dcm["median"] == pytest.approx(100 * d["median"], rel=0.05) and not dcm["misaligned"]


# ----------------------------------------------------------------------------- parametric

from hcdata.body import safe_pickle  # noqa: E402
from hcdata.body.model import (JOINT_TO_PART, SMPL_JOINTS, SMPL_PARENTS, SMPLX_JOINTS,  # noqa: E402
                              SMPLX_PARENTS, BodyModel, rodrigues)


def fake_model(v: np.ndarray, f: np.ndarray, parents: np.ndarray, n_shape: int, seed=0,
               weights: np.ndarray | None = None) -> dict:
    """SMPL-like model dict: joints regressed from vertex groups, one-hot skinning by group."""
    rng = np.random.default_rng(seed)
    J, V = len(parents), len(v)
    if weights is None:
        group = rng.integers(0, J, V)
        weights = np.eye(J)[group]
    Jreg = weights.T / weights.sum(0)[:, None].clip(1e-9)  # joint = centroid of its vertices
    d = {"v_template": v.astype(np.float64), "f": f.astype(np.uint32),
         "shapedirs": rng.normal(0, 0.01, (V, 3, n_shape)),
         "posedirs": rng.normal(0, 0.001, (V, 3, 9 * (J - 1))),
         "J_regressor": Jreg, "weights": weights,
         "kintree_table": np.stack([np.where(parents < 0, 2**32 - 1, parents), np.arange(J)]).astype(np.uint32)}
    if J == 55:
        for s in "lr":
            d[f"hands_components{s}"] = np.linalg.qr(rng.normal(size=(45, 45)))[0]
            d[f"hands_mean{s}"] = rng.normal(0, 0.1, 45)
    return d


def small_mesh(n_sub=2):
    m = trimesh.creation.icosphere(subdivisions=n_sub)
    return np.asarray(m.vertices), np.asarray(m.faces)


def descendants(parents, k):
    out = {k}
    for j in range(len(parents)):
        p, chain = parents[j], [j]
        while p >= 0:
            if p in out:
                out.update(chain)
                break
            chain.append(p)
            p = parents[p]
    return out


def _model_from(d) -> BodyModel:
    return BodyModel(kind={24: "smpl", 55: "smplx"}[len(d["weights"].T)],
                     v_template=d["v_template"], faces=d["f"].astype(np.int64), shapedirs=d["shapedirs"],
                     posedirs=d["posedirs"], J_regressor=d["J_regressor"], weights=d["weights"],
                     parents=np.r_[-1, d["kintree_table"][0, 1:].astype(np.int64)],
                     hands_components=(d["hands_componentsl"], d["hands_componentsr"]) if "hands_meanl" in d else None,
                     hands_mean=(d["hands_meanl"], d["hands_meanr"]) if "hands_meanl" in d else None)


def test_lbs_zero_pose_is_template_plus_shape_blend():
    v, f = small_mesh()
    d = fake_model(v, f, SMPL_PARENTS, 10)
    m = _model_from(d)
    betas = np.linspace(-2, 2, 10)
    verts, joints = m.forward(betas=betas)
    expect = v + np.einsum("vds,s->vd", d["shapedirs"], betas)
    np.testing.assert_allclose(verts, expect, atol=1e-12)
    np.testing.assert_allclose(joints, d["J_regressor"] @ expect, atol=1e-12)


@pytest.mark.parametrize("k", [4, 18, 16])  # left_knee, left_elbow, left_shoulder (has children)
def test_lbs_90_degree_joint_rotation(k):
    v, f = small_mesh()
    d = fake_model(v, f, SMPL_PARENTS, 10, seed=k)
    m = _model_from(d)
    pose = np.zeros((24, 3))
    pose[k] = [0, 0, np.pi / 2]
    verts, joints = m.forward(pose=pose)
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])  # 90° about z
    np.testing.assert_allclose(rodrigues(pose[k:k + 1])[0], R, atol=1e-12)
    Jt = d["J_regressor"] @ v
    feat = np.zeros(9 * 23)
    feat[9 * (k - 1):9 * k] = (R - np.eye(3)).ravel()
    v_posed = v + d["posedirs"].reshape(len(v) * 3, -1).dot(feat).reshape(-1, 3)
    group = d["weights"].argmax(1)
    moving = np.isin(group, list(descendants(SMPL_PARENTS, k)))
    expect = v_posed.copy()
    expect[moving] = Jt[k] + (v_posed[moving] - Jt[k]) @ R.T
    np.testing.assert_allclose(verts, expect, atol=1e-10)
    assert moving.any() and (~moving).any()
    # A child joint of k swings around k; k itself stays put.
    np.testing.assert_allclose(joints[k], Jt[k], atol=1e-12)
    for c in np.nonzero(SMPL_PARENTS == k)[0]:
        np.testing.assert_allclose(joints[c], Jt[k] + R @ (Jt[c] - Jt[k]), atol=1e-12)


def test_lbs_chain_composition_and_global_orient():
    v, f = small_mesh()
    d = fake_model(v, f, SMPL_PARENTS, 10, seed=3)
    d["posedirs"][:] = 0
    m = _model_from(d)
    a, b = 16, 18  # left_shoulder -> left_elbow
    pose = np.zeros((24, 3))
    pose[a], pose[b], pose[0] = [0.3, 0, 0], [0, 0.7, 0], [0, 0, 0.2]
    verts, _ = m.forward(pose=pose)
    Ra, Rb, R0 = (rodrigues(pose[i:i + 1])[0] for i in (a, b, 0))
    Jt = d["J_regressor"] @ v
    sel = d["weights"].argmax(1) == b
    # Walk the chain pelvis -> spine... -> shoulder -> elbow by hand: only 0, a, b rotate.
    def world(x):
        y = Jt[b] + (x - Jt[b]) @ Rb.T
        y = Jt[a] + (y - Jt[a]) @ Ra.T
        return Jt[0] + (y - Jt[0]) @ R0.T
    np.testing.assert_allclose(verts[sel], world(v[sel]), atol=1e-10)


def test_skinning_weight_part_table():
    names = {"smpl": SMPL_JOINTS, "smplx": SMPLX_JOINTS}
    expect = {"left_hip": "Left_Upper_Leg", "right_knee": "Right_Lower_Leg", "left_ankle": "Left_Foot",
              "left_shoulder": "Left_Upper_Arm", "right_elbow": "Right_Lower_Arm",
              "left_wrist": "Left_Hand", "neck": "Face_Neck", "head": "Face_Neck",
              "spine3": "Torso", "right_collar": "Torso"}
    for kind in ("smpl", "smplx"):
        for j, part in expect.items():
            assert CLASS_NAMES[JOINT_TO_PART[kind][names[kind].index(j)]] == part
    assert CLASS_NAMES[JOINT_TO_PART["smplx"][SMPLX_JOINTS.index("right_thumb3")]] == "Right_Hand"
    assert CLASS_NAMES[JOINT_TO_PART["smplx"][SMPLX_JOINTS.index("jaw")]] == "Face_Neck"
    assert set(JOINT_TO_PART["smpl"]) == set(BODY_CLASSES)


# ---- model files on disk: .npz and a chumpy / TrackedArray / sparse .pkl

class _FakeCh:
    """Pickles as chumpy.ch.Ch with state {'x': array}, like the official SMPL pkl files."""

    def __init__(self, x):
        self.x = np.asarray(x)


def _dump_chumpy_pkl(d: dict, path: Path):
    import sys
    import types

    from scipy import sparse

    mod = types.ModuleType("chumpy.ch")
    _FakeCh.__module__, _FakeCh.__qualname__ = "chumpy.ch", "Ch"
    mod.Ch = _FakeCh
    pkg = types.ModuleType("chumpy")
    pkg.ch = mod
    out = dict(d)
    out["v_template"] = trimesh.caching.tracked_array(d["v_template"])
    out["shapedirs"] = _FakeCh(d["shapedirs"])
    out["posedirs"] = _FakeCh(d["posedirs"])
    out["weights"] = _FakeCh(d["weights"])
    out["J_regressor"] = sparse.csc_matrix(d["J_regressor"])
    old = {k: sys.modules.get(k) for k in ("chumpy", "chumpy.ch")}
    sys.modules.update({"chumpy": pkg, "chumpy.ch": mod})
    try:
        path.write_bytes(pickle.dumps(out, protocol=2))
    finally:
        for k, m in old.items():
            if m is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = m
    assert b"chumpy.ch" in path.read_bytes() and b"TrackedArray" in path.read_bytes()


@pytest.fixture(scope="module")
def smpl_on_template(tmp_path_factory):
    """A fake SMPL on the real template: one-hot weights chosen from the geometric part table."""
    v, f = read_obj_vertices_faces(BODY / "human_man.obj")
    table = part_table("smpl")
    first_joint = {int(p): int(np.nonzero(JOINT_TO_PART["smpl"] == p)[0][0]) for p in np.unique(table)}
    weights = np.full((len(v), 24), 0.01)
    weights[np.arange(len(v)), [first_joint[int(p)] for p in table]] = 1.0
    weights /= weights.sum(1, keepdims=True)
    d = fake_model(v, f, SMPL_PARENTS, 10, weights=weights)
    d["posedirs"] = d["posedirs"].astype(np.float32)
    root = tmp_path_factory.mktemp("models")
    np.savez(root / "SMPL_NEUTRAL.npz", **d)
    _dump_chumpy_pkl(d, root / "SMPL_MALE.pkl")
    return root, d


def test_npz_and_chumpy_pkl_models_agree(smpl_on_template):
    root, d = smpl_on_template
    a, b = BodyModel.load(root / "SMPL_NEUTRAL.npz"), BodyModel.load(root / "SMPL_MALE.pkl")
    assert a.kind == b.kind == "smpl" and a.n_joints == 24
    for k in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "parents", "faces"):
        np.testing.assert_allclose(getattr(a, k), getattr(b, k), err_msg=k)
    pose = np.random.default_rng(0).normal(0, 0.3, (24, 3))
    np.testing.assert_allclose(a.forward(np.ones(10), pose)[0], b.forward(np.ones(10), pose)[0])
    np.testing.assert_array_equal(a.part_labels(), part_table("smpl"))


def test_parametric_smpl_body_from_params(smpl_on_template, tmp_path):
    root, d = smpl_on_template
    rng = np.random.default_rng(2)
    params = {"betas": rng.normal(size=(1, 10)), "global_orient": np.zeros((1, 3)),
              "body_pose": rng.normal(0, 0.2, (1, 69)), "transl": np.array([0.0, 0.1, 0.0])}
    p = tmp_path / "fit.npz"
    np.savez(p, **params)
    body = load_body(p, kind_hint="smpl", model_dir=root, gender="neutral")
    assert body.kind == "smpl" and body.topology == "smpl" and body.vertices.shape == (6890, 3)
    m = BodyModel.load(root / "SMPL_NEUTRAL.npz")
    pose = np.zeros((24, 3))
    pose[1:] = params["body_pose"].reshape(23, 3)
    np.testing.assert_allclose(body.vertices, m.forward(params["betas"], pose)[0] + [0, 0.1, 0])
    np.testing.assert_array_equal(body.parts, part_table("smpl"))
    assert set(AIM_JOINTS) <= set(body.joints) and "skel_left_wrist" in body.joints


@pytest.fixture(scope="module")
def smplx_models(tmp_path_factory):
    v, f = small_mesh(3)
    root = tmp_path_factory.mktemp("smplx")
    neutral = fake_model(v, f, SMPLX_PARENTS, 20, seed=5)
    male = dict(neutral, v_template=v * 1.1)
    np.savez(root / "SMPLX_NEUTRAL.npz", **neutral)
    (root / "smplx").mkdir()
    np.savez(root / "smplx" / "SMPLX_MALE.npz", **male)  # the smplx-package layout
    return root, neutral


def test_thuman_pkl_with_trackedarray_scale_and_pca_hands(smplx_models, tmp_path):
    root, d = smplx_models
    rng = np.random.default_rng(7)
    pca = rng.normal(size=(1, 12))
    p = {"betas": rng.normal(size=(1, 10)), "global_orient": rng.normal(0, 0.3, (1, 3)),
         "body_pose": rng.normal(0, 0.2, (1, 63)), "left_hand_pose": pca, "right_hand_pose": pca,
         "jaw_pose": rng.normal(0, 0.1, (1, 3)), "leye_pose": np.zeros((1, 3)),
         "reye_pose": np.zeros((1, 3)), "expression": rng.normal(size=(1, 10)),
         "scale": trimesh.caching.tracked_array(np.array([0.9])),
         "translation": trimesh.caching.tracked_array(np.array([0.1, -0.2, 0.3]))}
    path = tmp_path / "0001" / "smplx_param.pkl"
    path.parent.mkdir()
    path.write_bytes(pickle.dumps(p))
    body = load_body(path, kind_hint="smplx", model_dir=root)
    assert body.info["gender"] == "male"  # 12-D PCA hands = THuman2.0 = male model
    # Same fit with the PCA expanded to 45-D axis-angle gives the same body.
    comps = d["hands_componentsl"][:12], d["hands_componentsr"][:12]
    p45 = dict(p, left_hand_pose=pca @ comps[0], right_hand_pose=pca @ comps[1])
    path45 = tmp_path / "full.pkl"
    path45.write_bytes(pickle.dumps(p45))
    body45 = load_body(path45, kind_hint="smplx", model_dir=root, gender="male")
    np.testing.assert_allclose(body.vertices, body45.vertices, atol=1e-10)
    # body = SMPLX(params) * scale + translation
    m = BodyModel.load(root / "smplx" / "SMPLX_MALE.npz")
    from hcdata.body.model import full_pose, load_params
    raw, _ = m.forward(p["betas"], full_pose(m, load_params(path)), p["expression"])
    np.testing.assert_allclose(body.vertices, raw * 0.9 + [0.1, -0.2, 0.3], atol=1e-10)
    assert not np.allclose(raw, m.forward(p["betas"], full_pose(m, load_params(path)))[0])  # expr used


def test_2k2k_json_neutral(smplx_models, tmp_path):
    root, d = smplx_models
    rng = np.random.default_rng(8)
    p = {"global_orient": [[0.1, 0.2, 0.3]], "transl": [[0.0, 1.0, 0.0]], "betas": [list(rng.normal(size=10))],
         "body_pose": [list(rng.normal(0, 0.1, 63))], "jaw_pose": [[0, 0, 0]],
         "left_hand_pose": [list(rng.normal(0, 0.1, 45))], "right_hand_pose": [list(rng.normal(0, 0.1, 45))],
         "expression": [[0.0] * 10]}
    import json
    path = tmp_path / "00001.json"
    path.write_text(json.dumps(p))
    body = load_body(path, model_dir=root)
    assert body.kind == "smplx" and body.info["gender"] == "neutral"
    m = BodyModel.load(root / "SMPLX_NEUTRAL.npz")
    pose = np.zeros((55, 3))
    pose[0] = p["global_orient"][0]
    pose[1:22] = np.reshape(p["body_pose"], (21, 3))
    pose[25:40] = (np.ravel(p["left_hand_pose"]) + d["hands_meanl"]).reshape(15, 3)
    pose[40:55] = (np.ravel(p["right_hand_pose"]) + d["hands_meanr"]).reshape(15, 3)
    np.testing.assert_allclose(body.vertices, m.forward(p["betas"], pose)[0] + [0, 1, 0], atol=1e-10)
    flat = load_body(path, model_dir=root, flat_hand_mean=True)
    assert not np.allclose(flat.vertices, body.vertices)


def test_missing_model_file_is_a_clear_error(tmp_path):
    p = tmp_path / "fit.json"
    p.write_text('{"betas": [[0,0,0,0,0,0,0,0,0,0]], "body_pose": [[%s]]}' % ",".join(["0"] * 63))
    with pytest.raises(BodyError, match="SMPLX"):
        load_body(p, kind_hint="smplx", model_dir=tmp_path)


# ---- hostile pickles

class _Evil:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        import os
        return (os.system, (f"touch {self.marker}",))


def test_malicious_pickle_refused(tmp_path):
    marker = tmp_path / "pwned"
    evil = pickle.dumps({"betas": np.zeros(10), "x": _Evil(marker)})
    with pytest.raises(safe_pickle.UnsafePickleError, match="system"):
        safe_pickle.loads(evil)
    for name in ("smplx_param.pkl", "SMPLX_NEUTRAL.pkl"):
        (tmp_path / name).write_bytes(evil)
    with pytest.raises(BodyError, match="refusing"):
        load_body(tmp_path / "smplx_param.pkl", kind_hint="smplx", model_dir=tmp_path)
    with pytest.raises(BodyError, match="refusing"):
        BodyModel.load(tmp_path / "SMPLX_NEUTRAL.pkl")
    assert not marker.exists()
    # Other classic gadgets: builtins.eval, a class from an arbitrary module.
    for payload in (b"cbuiltins\neval\n(S'1+1'\ntR.", b"csubprocess\nPopen\n(S'ls'\ntR."):
        with pytest.raises(safe_pickle.UnsafePickleError):
            safe_pickle.loads(payload)


def test_safe_pickle_reads_numpy_sparse_trackedarray():
    from scipy import sparse
    obj = {"a": np.arange(6.0).reshape(2, 3), "s": sparse.csc_matrix(np.eye(3)),
           "t": trimesh.caching.tracked_array(np.ones(2)), "f": np.float32(2.5), "n": [1, (2, 3)]}
    for proto in (2, 4, 5):
        out = safe_pickle.loads(pickle.dumps(obj, protocol=proto))
        np.testing.assert_array_equal(out["a"], obj["a"])
        np.testing.assert_array_equal(out["s"], np.eye(3))
        assert type(out["t"]) is np.ndarray and out["f"] == 2.5 and out["n"] == [1, (2, 3)]
