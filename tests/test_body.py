"""Body prior: mesh-only bodies (shipped part tables), parametric LBS, safe unpickling, alignment."""
from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from hcdata.body import (AIM_JOINTS, BODY_CLASSES, Body, BodyError, load_body, load_body_mesh,
                         part_table, read_obj_vertices_faces, region_table, scan_to_body_distance)
from hcdata.classes import CLASS_ID, CLASS_NAMES
from hcdata.renders import Normalization

BODY = Path(__file__).resolve().parents[1] / ".." / "shared" / "testdata" / "body"
MESHES = {"human_man.obj": "smpl", "human_woman.obj": "smpl", "human_neutral.obj": "smplx"}


def _bbox_normalization(v: np.ndarray) -> Normalization:
    lo, hi = v.min(0), v.max(0)
    return Normalization(center=(lo + hi) / 2, scale=2.0 / (hi - lo).max())


# ----------------------------------------------------------------------------- mesh bodies

@pytest.mark.parametrize("name,topo", sorted(MESHES.items()))
def test_shared_meshes_load_with_plausible_parts(name, topo):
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
