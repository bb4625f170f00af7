"""Labels on the scan surface: the face_id pass, fusion, fill, consistency, propagate_mask.

References are independent of the code under test: the face_id pass is checked against the
mesh projected by hand (2D barycentrics, perspective-correct depth); fusion and propagation
against per-triangle ground truth derived here from synth's own per-vertex parts.
"""
import shutil

import numpy as np
import pytest

from hcdata import format as fmt, geometry
from hcdata.classes import CLASS_ID, IGNORE, body_prior_labels
from hcdata.labels.consistency import cross_view_consistency
from hcdata.labels.fuse import FUSED_DIR, fuse_scan
from hcdata.labels.labelsets import read_set
from hcdata.labels.surface import ScanSurface, fill_unseen, open_surface, propagate_mask
from hcdata.renders import load_scan

LABEL_VIEWS = ("full_000", "full_003", "full_006", "full_009", "upper_000", "upper_006", "face_000", "face_006")


def gt_faces(scan_id: str) -> np.ndarray:
    """Per-triangle class of a synth scan: majority of its corners' gt_parts (ties: corner 0)."""
    from hcdata.synth.humans import make_human

    h = make_human(int(scan_id.split("_")[-1]))  # write_samples(seed=0): scan i is make_human(i)
    corner = h["labels"][h["faces"]].astype(np.int64)
    out = corner[:, 0].copy()
    two = corner[:, 1] == corner[:, 2]
    out[two] = corner[two, 1]
    return out.astype(np.uint8)


def gt_map(scan, view, per_face):
    ids = scan.read(view, "face_id")
    return np.concatenate([[0], per_face]).astype(np.uint8)[ids]


@pytest.fixture
def scan_copy(rendered, tmp_path):
    """A private copy of the first rendered synth scan (tests write labels into it)."""
    src = sorted(p for p in rendered.iterdir() if p.is_dir())[0]
    dst = tmp_path / src.name
    shutil.copytree(src, dst)
    return dst


def write_labels(scan_dir, maps):
    for v, m in maps.items():
        fmt.write_png(fmt.label_path(scan_dir, v), m)


# ---------------------------------------------------------------- face_id pass
def test_face_id_encoding_is_exact():
    ids = np.array([[0, 1, 255, 256], [65535, 65536, 1 << 23, fmt.FACE_ID_MAX]], np.int32)
    stored = fmt.encode("face_id", ids)
    assert stored.dtype == np.uint8 and stored.shape == (2, 4, 3)
    assert stored[1, 3].tolist() == [255, 255, 255] and stored[0, 3].tolist() == [0, 1, 0]
    assert np.array_equal(fmt.decode("face_id", stored), ids)
    with pytest.raises(fmt.FormatError):
        fmt.encode("face_id", np.array([[-1]]))


@pytest.mark.parametrize("view", ["full_000", "full_004", "upper_007", "face_002"])
def test_face_id_matches_the_mesh_projected_by_hand(rendered, view):
    from hcdata.render.run import normalization_for
    from hcdata.scans import load_scan_mesh

    d = sorted(p for p in rendered.iterdir() if p.is_dir())[1]
    scan = load_scan(d)
    mesh = load_scan_mesh(scan.meta["source"]["mesh"])
    verts = geometry.transform_points(normalization_for(mesh.vertices).matrix, mesh.vertices)
    ids = scan.read(view, "face_id")
    assert ids.max() <= len(mesh.faces) == scan.meta["stats"]["n_faces"]
    assert np.array_equal(ids > 0, scan.read(view, "alpha") > 0)
    cam = scan.camera(view)
    uv, z = geometry.project(cam.K, cam.w2c, verts)
    iy, ix = np.nonzero(ids)
    tri = mesh.faces[ids[iy, ix] - 1]
    p = np.stack([ix + 0.5, iy + 0.5], 1)
    a, b, c = uv[tri[:, 0]], uv[tri[:, 1]], uv[tri[:, 2]]
    cross = lambda u, w: u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]  # noqa: E731
    area = cross(b - a, c - a)
    lam = np.stack([cross(b - p, c - p), cross(c - p, a - p), cross(a - p, b - p)], 1) / area[:, None]
    # every pixel centre lies inside its triangle's projection: signed distance to each edge,
    # in pixels, no further out than GL's sub-pixel snapping (1/256 px on llvmpipe)
    edge = np.stack([np.linalg.norm(c - b, axis=1), np.linalg.norm(a - c, axis=1), np.linalg.norm(b - a, axis=1)], 1)
    dist = lam * np.abs(area)[:, None] / edge
    assert dist.min() > -1 / 64, dist.min()
    inv_z = (lam / z[tri]).sum(1)  # perspective-correct depth
    assert np.abs(1.0 / inv_z - scan.read(view, "depth")[iy, ix]).max() < 2e-4


# ---------------------------------------------------------------- fill on a toy mesh
def test_fill_gives_unseen_triangles_their_neighbours_class():
    # a strip of 5 triangles, each sharing an edge with the next: 0-1-2-3-4, plus a loose one
    faces = np.array([[0, 1, 2], [1, 3, 2], [2, 3, 4], [3, 5, 4], [4, 5, 6], [7, 8, 9]])
    surf = ScanSurface(None, faces)
    labels = np.array([3, IGNORE, IGNORE, IGNORE, 7, IGNORE], np.uint8)
    out, n = fill_unseen(surf, labels)
    # by hand: triangle 1 touches 0 (3) and 2,3,4 via vertices 2,3 -> neighbours 0 and 4? no:
    # 1 = {1,3,2} shares vertices with 0 {0,1,2}, 2, 3 ({3}); not with 4 {4,5,6}.  Round 1:
    # 1 -> 3 (only labelled neighbour 0); 2 {2,3,4} touches 0 (vertex 2) and 4 (vertex 4): tie
    # 3 vs 7 -> argmax takes the lower id, 3; 3 {3,5,4} touches 4 only -> 7. Loose: stays 255.
    assert out.tolist() == [3, 3, 3, 7, 7, IGNORE] and n == 3


# ---------------------------------------------------------------- fusion
def test_fusion_corrects_a_corrupted_view_and_flags_it(scan_copy):
    scan = load_scan(scan_copy)
    per_face = gt_faces(scan.scan_id)
    maps = {v: gt_map(scan, v, per_face) for v in LABEL_VIEWS}
    truth = maps["full_000"].copy()
    bad = maps["full_000"].copy()
    # a leaked mask: the whole upper body of the front view labelled Apparel
    h = bad.shape[0]
    leak = (truth > 0)
    leak[int(0.55 * h):] = False
    bad[leak] = CLASS_ID["Apparel"]
    maps["full_000"] = bad
    write_labels(scan_copy, maps)
    rec = fuse_scan(scan_copy)
    fused = read_set(load_scan(scan_copy), FUSED_DIR)
    assert len(fused) == 36
    fixed = (fused["full_000"][leak] == truth[leak]).mean()
    assert fixed > 0.95, fixed
    assert rec["outliers"] == ["full_000"], rec["views"]
    assert rec["views"]["full_000"]["kept"] < 0.8
    assert all(rec["views"][v]["kept"] > 0.97 for v in LABEL_VIEWS[1:])


def test_fusion_fills_a_triangle_no_view_labelled(scan_copy):
    scan = load_scan(scan_copy)
    surf = open_surface(scan)
    per_face = gt_faces(scan.scan_id)
    maps = {v: gt_map(scan, v, per_face) for v in LABEL_VIEWS}
    ids0 = scan.read("full_000", "face_id")
    # a triangle well seen from the front whose welded neighbours all share its class
    counts = np.bincount(ids0.ravel(), minlength=surf.n_faces + 1)[1:]
    faces = surf.faces
    for f in np.argsort(-counts):
        nb = np.flatnonzero(np.isin(faces, faces[f]).any(1))
        if len(set(per_face[nb].tolist())) == 1:
            break
    cls = int(per_face[f])
    for v in LABEL_VIEWS:
        maps[v][scan.read(v, "face_id") == f + 1] = IGNORE
    write_labels(scan_copy, maps)
    rec = fuse_scan(scan_copy, consistency=False)
    assert rec["unseen_faces_filled"] >= 1
    out = fmt.read_png(scan_copy / FUSED_DIR / "full_000.png")
    assert (out[ids0 == f + 1] == cls).all() and (ids0 == f + 1).sum() >= 2


def test_fused_auto_labels_are_consistent(scan_copy):
    scan = load_scan(scan_copy)
    maps = {v: body_prior_labels(scan.read(v, "alpha") > 0, scan.read(v, "parts")) for v in LABEL_VIEWS}
    write_labels(scan_copy, maps)
    before = cross_view_consistency(scan, maps)
    rec = fuse_scan(scan_copy)
    assert rec["consistency"] >= 0.995 and rec["consistency"] >= before - 1e-3, (before, rec["consistency"])


# ---------------------------------------------------------------- consistency
def test_consistency_of_exact_labels_is_one_and_drops_for_a_shifted_view(rendered):
    d = sorted(p for p in rendered.iterdir() if p.is_dir())[0]
    scan = load_scan(d)
    per_face = gt_faces(scan.scan_id)
    maps = {v: gt_map(scan, v, per_face) for v in LABEL_VIEWS}
    exact = cross_view_consistency(scan, maps)
    shift = {k: cross_view_consistency(scan, dict(maps, full_000=np.roll(maps["full_000"], k, axis=1)))
             for k in (1, 2, 3)}
    assert exact == 1.0  # one class per triangle, drawn through face_id: exact by construction
    # A one-pixel shift stays invisible: an interior pixel of the shifted map has the class of
    # its whole 3×3 neighbourhood, which includes the true pixel. From two pixels on it shows.
    assert shift[1] == 1.0
    assert shift[2] < exact - 5e-4 and shift[3] < shift[2] - 2e-3, shift
