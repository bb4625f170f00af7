"""hcdata ingest: synthetic captures (a synthetic human photographed through the project's
renderer) written in the MVHumanNet and EasyMocap layouts, ingested, and checked against the
source files (cameras, independently through cv2.projectPoints) and against direct renders."""
from __future__ import annotations

import json
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from hcdata import format as fmt, geometry
from hcdata.renders import load_scan

SIZE = 96


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    from hcdata.ingest import IngestOptions, discover, ingest_all
    from hcdata.ingest.synthetic import write_capture

    root = tmp_path_factory.mktemp("captures")
    gt = {"mvhumannet": write_capture(root / "mvh" / "100001", "mvhumannet", n_cameras=5, photo_size=(306, 256),
                                      seed=1, cut_off=4),
          "multiview": write_capture(root / "mv" / "studio", "multiview", n_cameras=5, photo_size=(320, 240),
                                     seed=2)}
    out = root / "renders"
    for layout, r in (("mvhumannet", root / "mvh"), ("multiview", root / "mv")):
        res = ingest_all(discover(r, layout), out, IngestOptions(size=SIZE))
        assert [x.status for x in res] == ["rendered"], [x.reason for x in res]
    return {"root": root, "out": out, "gt": gt,
            "ids": {"mvhumannet": "100001_000000", "multiview": "studio_000000"}}


def _cv_project(K_src, R, t, pts):
    """Source-convention pixels (integer centres) by OpenCV from the raw file values."""
    uv, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), cv2.Rodrigues(np.asarray(R, np.float64))[0],
                              np.asarray(t, np.float64), np.asarray(K_src, np.float64), None)
    return uv.reshape(-1, 2)


def _raw_cameras(layout, root):
    """{camera: (K_src at the stored photo size, R, t in metres)} straight from the files."""
    if layout == "mvhumannet":
        K = np.array(json.loads((root / "camera_intrinsics.json").read_text())["intrinsics"])
        scale = pickle.loads((root / "camera_scale.pkl").read_bytes())
        assert abs(scale - 120 / 65) > 1e-6  # so the full size is 2448×2048
        photo = cv2.imread(str(next((root / "images_lr").glob("*/0005_img.png"))))
        s = photo.shape[1] / 2448.0
        # integer-centre convention: a pixel-edge scale of the image maps c -> (c + .5)·s − .5
        Ks = np.array([[K[0, 0] * s, 0, (K[0, 2] + 0.5) * s - 0.5], [0, K[1, 1] * s, (K[1, 2] + 0.5) * s - 0.5],
                       [0, 0, 1]])
        ext = json.loads((root / "camera_extrinsics.json").read_text())
        return {k.split("_")[-1].split(".")[0]: (Ks, np.array(v["rotation"]), np.array(v["translation"]) / 1000 * scale)
                for k, v in ext.items()}
    fi = cv2.FileStorage(str(root / "intri.yml"), cv2.FILE_STORAGE_READ)
    fe = cv2.FileStorage(str(root / "extri.yml"), cv2.FILE_STORAGE_READ)
    names = [fi.getNode("names").at(i).string() for i in range(fi.getNode("names").size())]
    return {n: (fi.getNode(f"K_{n}").mat(), cv2.Rodrigues(fe.getNode(f"R_{n}").mat())[0], fe.getNode(f"T_{n}").mat())
            for n in names}


@pytest.mark.parametrize("layout", ["mvhumannet", "multiview"])
def test_cameras_exact_against_source_files(captures, layout):
    """Every ingested view projects source-world points where OpenCV, fed the raw file values,
    puts them in the photo, moved by the crop (+0.5: pixel centres): to 1e-6 px."""
    root = next((captures["root"] / ("mvh" if layout == "mvhumannet" else "mv")).iterdir())
    scan = load_scan(captures["out"] / captures["ids"][layout])
    raw = _raw_cameras(layout, root)
    rng = np.random.default_rng(0)
    body_src = captures["gt"][layout]["frames"][0]["body_vertices"]
    pts_src = body_src[rng.choice(len(body_src), 200, replace=False)]
    pts_n = geometry.transform_points(scan.normalization.matrix, pts_src)
    crops = scan.meta["capture"]["cameras"]
    n = 0
    for cam in scan.cameras:
        src = cam.name.split("_", 1)[1]
        K_src, R, t = raw[src]
        x0, y0, side = crops[src]["crops"][cam.tier]
        want = (_cv_project(K_src, R, t, pts_src) + 0.5 - [x0, y0]) * (SIZE / side)
        got, z = geometry.project(cam.K, cam.w2c, pts_n)
        assert np.abs(got - want).max() < 1e-6, (cam.name, np.abs(got - want).max())
        # depth in normalized units: the source camera's z times the normalization scale
        z_src = (pts_src @ np.asarray(R).T + np.asarray(t).reshape(3))[:, 2]
        assert np.allclose(z, z_src * scan.normalization.scale, rtol=1e-9)
        assert geometry.is_rotation(cam.w2c[:3, :3], 1e-9)
        n += 1
    assert n >= 12


def test_crop_K_hand_computation():
    from hcdata.ingest.crop import Crop, cut, square_around

    K = np.array([[1000.0, 0, 640.5], [0, 1000.0, 360.5], [0, 0, 1]])
    c = Crop(100, 50, 400)  # 400 px square from (100, 50), resized to 200: s = 0.5
    assert np.allclose(c.K(K, 200), [[500, 0, 270.25], [0, 500, 155.25], [0, 0, 1]])
    assert square_around(300.0, 250.0, 99.2) == Crop(250, 200, 100)
    # the resize agrees with that K: a one-pixel dot at photo pixel (301, 151) (centre 301.5, 151.5)
    # lands at (301.5 - 100) * 0.5 = 100.75 -> covers output pixels 100 (x) and 50 (y).
    img = np.zeros((720, 1280), np.uint8)
    img[150:152, 300:302] = 255  # 2×2 photo pixels = exactly output pixel (100, 50)
    out = cut(img, c, 200)
    assert out[50, 100] == 255 and out.sum() == 255
    # outside the photo: zeros
    assert cut(img, Crop(-10, -10, 20), 20)[:10].max() == 0


@pytest.mark.parametrize("layout", ["mvhumannet", "multiview"])
def test_views_equal_direct_render(captures, layout):
    """The ingested photos, masks and body passes equal what the renderer draws directly with the
    view's camera (the photo was drawn at another size, so rgb/alpha agree up to resampling)."""
    from hcdata.render import shading
    from hcdata.render.raster_gl import FaceIdRenderer
    from hcdata.render.run import body_images, body_surface
    from hcdata.body import load_body_mesh

    from hcdata.synth.humans import make_human

    gt = captures["gt"][layout]
    scan = load_scan(captures["out"] / captures["ids"][layout])
    T = scan.normalization.matrix
    h = make_human((1 if layout == "mvhumannet" else 2) * 100, template="smplx_neutral")
    surf = shading.Surface.from_arrays(geometry.transform_points(T, gt["frames"][0]["scan_vertices"]), gt["faces"],
                                       vertex_colors=h["colors"])
    body = load_body_mesh(scan.meta["source"]["body"]["path"]).transformed(T)
    bsurf = body_surface(body)
    ious, diffs = [], []
    with FaceIdRenderer(SIZE, SIZE) as r:
        r.set_mesh("scan", surf.vertices, surf.faces, double_sided=True)
        r.set_mesh("body", bsurf.vertices, bsurf.faces, double_sided=False)
        for cam in scan.cameras:
            hits = shading.intersect(surf, r.face_ids("scan", cam.K, cam.w2c), cam.K, cam.w2c)
            a = scan.read(cam.name, "alpha") > 0
            ious.append((a & hits.mask).sum() / max(1, (a | hits.mask).sum()))
            both = a & hits.mask
            rgb = shading.scatter(hits, shading.albedo(surf, hits), 0)
            diffs.append(np.abs(scan.read(cam.name, "rgb")[both].astype(float) - rgb[both]).mean())
            direct = body_images(r, bsurf, cam)
            for p in ("body_depth", "body_normal", "parts"):
                want = fmt.decode(p, fmt.encode(p, direct[p]))
                assert np.array_equal(scan.read(cam.name, p), want), (cam.name, p)
    assert min(ious) > 0.85 and np.mean(ious) > 0.93, ious
    assert np.mean(diffs) < 25, diffs
    # the body lands on the person: body pixels inside the mask
    for cam in scan.cameras[:4]:
        b = scan.read(cam.name, "body_depth") > 0
        assert (b & (scan.read(cam.name, "alpha") > 0)).sum() > 0.9 * b.sum()


def test_entry_layout_and_left_out_views(captures):
    scan = load_scan(captures["out"] / "100001_000000")
    m = scan.meta
    assert m["source"]["layout"] == "mvhumannet" and m["passes"] == ["rgb", "alpha", "body_normal", "body_depth",
                                                                    "parts"]
    names = scan.view_names
    assert "full_CC32871A000" in names and all(fmt.SAFE_NAME.fullmatch(v) for v in names)
    assert {c.tier for c in scan.cameras} == {"full", "upper", "face"}
    out = {(x["camera"], x["tier"]): x["reason"] for x in m["capture"]["views_left_out"]}
    assert "cut off" in out[("CC32871A004", "full")]
    assert not any(v.endswith("CC32871A004") and v.startswith("full") for v in names)
    # the body in [-1, 1]^3, touching it along its longest axis
    v = scan.body["vertices"]
    assert np.abs(v).max() == pytest.approx(1.0, abs=1e-5)
    # rgb is 0 off the mask, like rendered scans
    for c in scan.cameras[:3]:
        a = scan.read(c.name, "alpha") == 0
        assert scan.read(c.name, "rgb")[a].max() == 0


def test_cli_part_resume_and_bad_input(captures, tmp_path):
    from typer.testing import CliRunner

    from hcdata.cli import app
    from hcdata.ingest.synthetic import write_capture

    root = tmp_path / "caps"
    write_capture(root / "a", "multiview", n_cameras=3, photo_size=(160, 120), seed=3, n_frames=2)
    out = tmp_path / "r"
    run = CliRunner().invoke
    res = run(app, ["ingest", "multiview", str(root), "--out", str(out), "--size", "48", "--part", "0/2"])
    assert res.exit_code == 0, res.output
    assert len(list(out.glob("a_*/meta.json"))) == 1
    res = run(app, ["ingest", "multiview", str(root), "--out", str(out), "--size", "48", "--frames", "0:2"])
    assert res.exit_code == 0 and "1 ingested, 1 already done" in res.output, res.output
    # a broken calibration: one line naming the file, recorded in failures.json, no traceback
    (root / "a" / "extri.yml").write_text("%YAML:1.0\nnames: [\n")
    res = run(app, ["ingest", "multiview", str(root), "--out", str(tmp_path / "r2"), "--size", "48", "--strict"])
    assert res.exit_code == 1 and "Traceback" not in res.output
    fails = json.loads((tmp_path / "r2" / "failures.json").read_text())
    assert len(fails) == 2 and all("extri.yml" in f["reason"] for f in fails), fails
    # a missing mask: that camera's views are left out with the reason
    (root / "a" / "extri.yml").unlink()
    write_capture(root / "a", "multiview", n_cameras=3, photo_size=(160, 120), seed=3, n_frames=1)
    (root / "a" / "masks" / "CC32871A001" / "000000.png").unlink()
    res = run(app, ["ingest", "multiview", str(root / "a"), "--out", str(tmp_path / "r3"), "--size", "48"])
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "r3" / "a_000000" / "meta.json").read_text())
    assert {"camera": "CC32871A001", "tier": "*", "reason": "no mask for this photo"} in m["capture"]["views_left_out"]
    bad = run(app, ["ingest", "multiview", str(root), "--out", str(out), "--frames", "x:y"])
    assert bad.exit_code == 2 and "--frames" in bad.output


def test_easymocap_rodrigues_only_and_distortion(tmp_path):
    """R_<cam> (Rodrigues) alone gives the same camera as Rot_; distortion undistorts the photo."""
    from hcdata.ingest.cameras import read_easymocap

    R = cv2.Rodrigues(np.array([[0.3], [-1.2], [0.4]]))[0]
    for with_rot in (True, False):
        fi = cv2.FileStorage(str(tmp_path / "intri.yml"), cv2.FILE_STORAGE_WRITE)
        fe = cv2.FileStorage(str(tmp_path / "extri.yml"), cv2.FILE_STORAGE_WRITE)
        fi.write("names", ["01"])
        fe.write("names", ["01"])
        fi.write("K_01", np.array([[800.0, 0, 511.5], [0, 801.0, 383.5], [0, 0, 1]]))
        fi.write("dist_01", np.array([[0.1, 0, 0, 0, 0]]))
        fi.write("H_01", 768)
        fi.write("W_01", 1024)
        fe.write("R_01", cv2.Rodrigues(R)[0])
        if with_rot:
            fe.write("Rot_01", R)
        fe.write("T_01", np.array([[0.1], [0.2], [3.0]]))
        fi.release()
        fe.release()
        c = read_easymocap(tmp_path / "intri.yml", tmp_path / "extri.yml")["01"]
        assert np.allclose(c.w2c[:3, :3], R, atol=1e-12) and np.allclose(c.w2c[:3, 3], [0.1, 0.2, 3.0])
        assert np.allclose(c.K, [[800, 0, 512], [0, 801, 384], [0, 0, 1]]) and (c.width, c.height) == (1024, 768)
        assert c.distorted


def test_mvhumannet_camera_names_and_full_size():
    from hcdata.ingest.cameras import mvh_camera_name, mvhumannet_full_size

    assert mvh_camera_name("1_CC32871A059.png") == "CC32871A059"
    assert mvhumannet_full_size(120 / 65) == (4096, 3000) and mvhumannet_full_size(100 / 65) == (2448, 2048)


def test_misaligned_body_is_flagged(tmp_path):
    """A body fit 25 cm off the person: most body pixels fall outside the mask, meta.json says
    misaligned, and the report flags it."""
    from hcdata.ingest import IngestOptions, discover, ingest_all
    from hcdata.ingest.synthetic import write_capture
    from hcdata.report.build import build_report

    for name, shift in (("good", 0.0), ("off", 0.25)):
        write_capture(tmp_path / "caps" / name, "multiview", n_cameras=3, photo_size=(160, 120), seed=6)
        obj = tmp_path / "caps" / name / "smplx" / "000000.obj"
        lines = [(f"v {float(p[1]) + shift} {p[2]} {p[3]}" if p[0] == "v" else ln)
                 for ln in obj.read_text().splitlines() for p in [ln.split()]]
        obj.write_text("\n".join(lines) + "\n")
    res = ingest_all(discover(tmp_path / "caps", "multiview"), tmp_path / "r", IngestOptions(size=48))
    assert [r.status for r in res] == ["rendered"] * 2, [r.reason for r in res]
    good, off = (json.loads((tmp_path / "r" / f"{n}_000000" / "meta.json").read_text())["body"]
                 for n in ("good", "off"))
    assert good["body_on_mask"]["median"] > 0.95 and not good["misaligned"]
    assert off["body_on_mask"]["median"] < 0.85 and off["misaligned"]
    rows = {r["id"]: [f for f, _ in r["flags"]] for r in build_report(tmp_path / "r", tmp_path / "rep", workers=1).rows}
    assert "misaligned" in rows["off_000000"] and "misaligned" not in rows["good_000000"]


def test_crop_without_the_person_is_left_out(tmp_path):
    """The mask blanked above the shoulders in one photo: its face view is left out with the
    reason, its full view stays (the person is still in the photo)."""
    from hcdata.ingest import IngestOptions, discover, ingest_all
    from hcdata.ingest.synthetic import write_capture

    gt = write_capture(tmp_path / "caps" / "s", "multiview", n_cameras=3, photo_size=(160, 120), seed=7)
    cam = gt["cameras"][0]
    uv, _z = geometry.project(cam.K, cam.w2c, gt["frames"][0]["body_vertices"])
    mpath = tmp_path / "caps" / "s" / "masks" / cam.name / "000000.png"
    m = cv2.imread(str(mpath), cv2.IMREAD_GRAYSCALE)
    top = int(uv[:, 1].min() + 0.22 * (uv[:, 1].max() - uv[:, 1].min()))  # above the shoulders
    m[:top] = 0
    cv2.imwrite(str(mpath), m)
    res = ingest_all(discover(tmp_path / "caps", "multiview"), tmp_path / "r", IngestOptions(size=48))
    assert [r.status for r in res] == ["rendered"], [r.reason for r in res]
    meta = json.loads((tmp_path / "r" / "s_000000" / "meta.json").read_text())
    out = {(x["camera"], x["tier"]): x["reason"] for x in meta["capture"]["views_left_out"]}
    assert "mask covers under" in out[(cam.name, "face")], out
    names = [c["name"] for c in meta["cameras"]]
    assert f"full_{cam.name}" in names and f"face_{cam.name}" not in names


def test_subject_height_in_any_world():
    """Upper/face framing uses the body's height along its own up axis, whatever the world's axes."""
    from hcdata.body import load_body_mesh
    from hcdata.ingest.entry import subject_height
    from hcdata.ingest.synthetic import _random_rotation

    body = load_body_mesh(Path(__file__).parent / "data" / "body" / "human_neutral.obj")
    h = float(np.ptp(body.vertices[:, 1]))  # the test mesh is +Y up
    T = np.eye(4)
    T[:3, :3] = _random_rotation(np.random.default_rng(3))
    assert subject_height(body) == pytest.approx(h, rel=0.02)
    assert subject_height(body.transformed(T)) == pytest.approx(subject_height(body), rel=1e-9)


def test_frames_find_params_only_with_body_models(tmp_path):
    """No body mesh: MVHumanNet params under smplx/<any>/<k>.json are used with --body-models,
    else the frame fails with one line saying so; --frames picks body indices."""
    from hcdata.ingest import discover, parse_frames
    from hcdata.scans import ScanError

    root = tmp_path / "100002"
    for k in (0, 1, 2):
        p = root / "images_lr" / "CC1" / f"{5 * (k + 1):04d}_img.jpg"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"")
        (root / "smplx" / "smpl_params").mkdir(parents=True, exist_ok=True)
        (root / "smplx" / "smpl_params" / f"{k:06d}.json").write_text("{}")
    (root / "camera_extrinsics.json").write_text("{}")
    frames = discover(root, "mvhumannet", parse_frames("1:3"), body_models=tmp_path)
    assert [f.scan_id for f in frames] == ["100002_000001", "100002_000002"]
    assert frames[0].body_path == root / "smplx" / "smpl_params" / "000001.json" and frames[0].body_kind is None
    bare = discover(root, "mvhumannet", parse_frames("0"))
    with pytest.raises(ScanError, match="--body-models"):
        bare[0].check()
    assert [f.frame for f in discover(root, "mvhumannet", parse_frames("0,2"), tmp_path)] == ["000000", "000002"]
