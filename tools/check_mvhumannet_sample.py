"""Check hcdata ingest's MVHumanNet cameras on the repository's real sample frame (by hand; the
sample is not redistributed with this project).

    python tools/check_mvhumannet_sample.py MVHumanNet/visual_smpl/data [--camera CC32871A059] [--out overlay.png]

Reads camera_intrinsics.json, camera_extrinsics.json, camera_scale.pkl with hcdata.ingest.cameras,
projects 000075_smplx.obj into 0380_img.jpg with the project's camera (pixel centres at +0.5)
and with OpenCV's projectPoints fed the raw file values, prints the largest difference (should
be 0 after the +0.5 px convention shift, nothing else) and where the body lands, and writes an
overlay of the projected vertices on the photo to look at.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from hcdata import geometry
from hcdata.body import read_obj_vertices_faces
from hcdata.ingest.cameras import read_camera_scale, read_mvhumannet
from hcdata.ingest.entry import photo_camera


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("data", type=Path)
    ap.add_argument("--camera", default="CC32871A059")
    ap.add_argument("--photo", default="0380_img.jpg")
    ap.add_argument("--body", default="000075_smplx.obj")
    ap.add_argument("--out", type=Path, default=Path("mvhumannet_sample_overlay.png"))
    a = ap.parse_args()
    cams = read_mvhumannet(a.data)
    img = cv2.imread(str(a.data / a.photo))
    if img is None:
        raise SystemExit(f"{a.data / a.photo}: missing or unreadable")
    h, w = img.shape[:2]
    cam, why = photo_camera(cams[a.camera], w, h)
    if cam is None:
        raise SystemExit(f"{a.data / a.photo}: {why}")
    v, _f = read_obj_vertices_faces(a.data / a.body)
    uv, z = geometry.project(cam.K, cam.w2c, v)
    # independent: the raw values through OpenCV (integer pixel centres)
    scale = read_camera_scale(a.data / "camera_scale.pkl")
    K = np.array(json.loads((a.data / "camera_intrinsics.json").read_text())["intrinsics"], float)
    ext = json.loads((a.data / "camera_extrinsics.json").read_text())
    e = next(x for k, x in ext.items() if k.rsplit(".", 1)[0].rsplit("_", 1)[-1] == a.camera)
    s = w / cams[a.camera].width
    Ks = K.copy()
    Ks[:2] *= s
    Ks[0, 2], Ks[1, 2] = (K[0, 2] + 0.5) * s - 0.5, (K[1, 2] + 0.5) * s - 0.5
    cv_uv, _ = cv2.projectPoints(v.reshape(-1, 1, 3), cv2.Rodrigues(np.array(e["rotation"], float))[0],
                                 np.array(e["translation"], float) / 1000 * scale, Ks, None)
    d = np.abs(uv - cv_uv.reshape(-1, 2) - 0.5).max()
    inside = ((uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h) & (z > 0)).mean()
    print(f"{len(cams)} cameras; photo {w}×{h}, camera calibrated for {cams[a.camera].width}×{cams[a.camera].height}")
    print(f"ours vs OpenCV on the raw values (+0.5 px convention shift): max difference {d:.2e} px")
    print(f"body depth {z.min():.2f}..{z.max():.2f} m; {inside:.1%} of its vertices project into the photo; "
          f"box x {uv[:, 0].min():.0f}..{uv[:, 0].max():.0f}, y {uv[:, 1].min():.0f}..{uv[:, 1].max():.0f}")
    for x, y in uv[::7]:
        if 0 <= x < w and 0 <= y < h:
            cv2.circle(img, (int(x), int(y)), 2, (0, 255, 0), -1)
    cv2.imwrite(str(a.out), img)
    print(f"overlay: {a.out}")


if __name__ == "__main__":
    main()
