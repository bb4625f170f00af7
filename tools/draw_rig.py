"""Draw the default camera rig around a synthetic human: docs/img/rig.png (top and side views)."""
from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from hcdata import geometry
from hcdata.render import normalization_for
from hcdata.render.rig import RigConfig, build_cameras
from hcdata.synth import make_human

COLORS = {"full": (200, 80, 30), "upper": (40, 160, 40), "face": (30, 60, 220)}  # BGR


def draw(out: Path) -> None:
    h = make_human(0, template="smpl_male")
    norm = normalization_for(h["scan_vertices"])
    verts = geometry.transform_points(norm.matrix, h["scan_vertices"])
    from hcdata.body import body_from_vertices

    body = body_from_vertices(h["body_vertices"], h["faces"], "mesh").transformed(norm.matrix)
    cams = build_cameras(RigConfig(), verts, body.joints)
    size, scale = 520, 75.0
    panels = []
    for title, axes in (("top view (x right, z down = toward front cameras)", (0, 2)),
                        ("side view (z right, y up)", (2, 1))):
        img = np.full((size, size, 3), 255, np.uint8)
        to_px = lambda p: (int(size / 2 + p[0] * scale), int(size / 2 - p[1] * scale if axes[1] == 1 else size / 2 + p[1] * scale))  # noqa: E731
        for p in verts[::7]:
            cv2.circle(img, to_px(p[list(axes)]), 1, (150, 150, 150), -1)
        for c in cams:
            C = geometry.camera_center(c.w2c)
            fwd = c.w2c[2, :3]
            a, b = to_px(C[list(axes)]), to_px((C + 0.35 * fwd)[list(axes)])
            cv2.arrowedLine(img, a, b, COLORS[c.tier], 1, tipLength=0.3)
            cv2.circle(img, a, 3, COLORS[c.tier], -1)
        cv2.putText(img, title, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
        for k, (tier, col) in enumerate(COLORS.items()):
            cv2.putText(img, tier, (8, size - 12 - 18 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5, col, 1)
        panels.append(img)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), np.concatenate(panels, 1))


if __name__ == "__main__":
    draw(Path(sys.argv[1] if len(sys.argv) > 1 else "docs/img/rig.png"))
