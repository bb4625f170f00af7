"""Generate the per-topology body-part tables in hcdata/body/data/ from the T-pose test meshes.

    .venv/bin/python tools/make_part_tables.py [--body-dir tests/data/body] [--png DIR]

Writes parts_smpl.npy (6890 uint8 Sapiens class ids), parts_smplx.npy (10475), and
regions_smpl.npy / regions_smplx.npy (uint8 REGION ids used for joint centroids: head, neck,
chest, pelvis). The templates are T-posed, feet at y = 0, facing +z, in metres, so the subject's
left is +x. Rules (landmarks are measured on each template, see docs/body.md):

  shoulder top  lowest height above which the |x| < 0.19 slice is narrower than the neck limit
  chin          first height above the neck's narrowest slice where the slice widens by 30 %
  armpit x      half width of the torso just below the armpits (+1 cm)
  wrist         narrowest arm cross-section in the distal 35 % of the arm
  elbow         52 % of the way from the armpit to the wrist
  crotch        lowest height whose horizontal trunk section is one loop, not two legs
  knee, ankle   28.5 % and 4.8 % of the height (standard anthropometric ratios)

  Face_Neck  above the shoulder top, inside the armpit planes
  arms       |x| beyond the armpit plane, above the armpit height − 6 cm; upper | lower | hand
             split at the elbow and the wrist
  legs       below the hip line y = crotch + 0.55·|x| (the line rises from the crotch to the hip);
             upper | lower | foot split at the knee and the ankle
  Torso      everything else
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hcdata.body import REGION, read_obj_vertices_faces  # noqa: E402
from hcdata.classes import CLASS_ID, PALETTE  # noqa: E402

TEMPLATES = {"smpl": "human_man.obj", "smplx": "human_neutral.obj"}


def _slice_halfwidth(v, y0, y1, xmax):
    m = (v[:, 1] >= y0) & (v[:, 1] < y1) & (np.abs(v[:, 0]) < xmax)
    return np.abs(v[m, 0]).max() if m.any() else 0.0


def _crotch(v: np.ndarray, f: np.ndarray, H: float) -> float:
    """Lowest height whose horizontal section of the trunk is one loop (two loops = two legs)."""
    import trimesh

    m = trimesh.Trimesh(v, f, process=False)
    ys = np.arange(0.35 * H, 0.60 * H, 0.0025 * H)
    ones = []
    for y in ys:
        sec = m.section([0, 1, 0], [0, y, 0])
        loops = [] if sec is None else [d for d in sec.discrete if abs(d[:, 0].mean()) < 0.3 * H]
        ones.append(len(loops) == 1)
    ones = np.array(ones)
    for i in range(len(ys) - 4):  # stable: one loop for five steps in a row
        if ones[i:i + 5].all():
            return float(ys[i])
    raise ValueError("no crotch found: is the template T-posed with feet at y = 0?")


def landmarks(v: np.ndarray, f: np.ndarray) -> dict:
    H = v[:, 1].max()
    step = 0.005 * H
    ys = np.arange(0.70 * H, 0.97 * H, step)
    hw = np.array([_slice_halfwidth(v, y, y + step, 0.11 * H) for y in ys])
    shoulder_w = hw[ys < 0.80 * H].max()
    neck_idx = np.nonzero((hw < 0.6 * shoulder_w) & (ys > 0.78 * H))[0]
    y_shoulder = ys[neck_idx[0]]
    neck_zone = (ys > y_shoulder) & (ys < y_shoulder + 0.06 * H)
    i_narrow = np.nonzero(neck_zone)[0][np.argmin(hw[neck_zone])]
    wider = np.nonzero((np.arange(len(ys)) > i_narrow) & (hw > 1.3 * hw[i_narrow]))[0]
    y_chin = ys[wider[0]]

    # Arms: vertices far from the midline at arm height.
    arm = (np.abs(v[:, 0]) > 0.16 * H) & (v[:, 1] > 0.65 * H)
    y_armpit = v[arm & (np.abs(v[:, 0]) < 0.18 * H), 1].min()
    below = (v[:, 1] > y_armpit - 0.08 * H) & (v[:, 1] < y_armpit - 0.02 * H) & (np.abs(v[:, 0]) < 0.16 * H)
    x_armpit = np.abs(v[below, 0]).max() + 0.01 * H / 1.75
    tip = np.abs(v[arm, 0]).max()
    xs = np.arange(x_armpit, tip, 0.005 * H)
    th = []
    for x in xs:
        m = arm & (np.abs(v[:, 0]) >= x) & (np.abs(v[:, 0]) < x + 0.005 * H)
        th.append(np.ptp(v[m, 1]) if m.sum() > 2 else np.inf)
    th = np.array(th)
    distal = xs > x_armpit + 0.65 * (tip - x_armpit)
    distal &= xs < tip - 0.06 * H  # stay off the fingers
    x_wrist = xs[distal][np.argmin(th[distal])]
    x_elbow = x_armpit + 0.52 * (x_wrist - x_armpit)

    y_crotch = _crotch(v, f, H)
    return dict(H=H, y_shoulder=y_shoulder, y_chin=y_chin, y_armpit=y_armpit, x_armpit=x_armpit,
                x_wrist=x_wrist, x_elbow=x_elbow, y_crotch=y_crotch, y_knee=0.285 * H,
                y_ankle=0.048 * H)


def label(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    L = landmarks(v, f)
    x, y = v[:, 0], v[:, 1]
    ax = np.abs(x)
    side = np.where(x > 0, "Left_", "Right_")  # subject faces +z: their left is +x
    parts = np.full(len(v), CLASS_ID["Torso"], np.uint8)

    def put(mask, name_fn):
        for s in ("Left_", "Right_"):
            m = mask & (side == s)
            parts[m] = CLASS_ID[s + name_fn]

    leg = y < L["y_crotch"] + 0.55 * ax
    put(leg & (y >= L["y_knee"]), "Upper_Leg")
    put(leg & (y < L["y_knee"]) & (y >= L["y_ankle"]), "Lower_Leg")
    put(leg & (y < L["y_ankle"]), "Foot")
    arm = (ax > L["x_armpit"]) & (y > L["y_armpit"] - 0.035 * L["H"])  # not the hips
    put(arm & (ax < L["x_elbow"]), "Upper_Arm")
    put(arm & (ax >= L["x_elbow"]) & (ax < L["x_wrist"]), "Lower_Arm")
    put(arm & (ax >= L["x_wrist"]), "Hand")
    head = (y > L["y_shoulder"]) & (ax <= L["x_armpit"])
    parts[head] = CLASS_ID["Face_Neck"]

    regions = np.zeros(len(v), np.uint8)
    regions[head & (y >= L["y_chin"])] = REGION["head"]
    regions[head & (y < L["y_chin"])] = REGION["neck"]
    torso = parts == CLASS_ID["Torso"]
    t_lo, t_hi = L["y_crotch"], L["y_shoulder"]
    regions[torso & (y > t_lo + 0.60 * (t_hi - t_lo))] = REGION["chest"]
    regions[torso & (y < t_lo + 0.25 * (t_hi - t_lo))] = REGION["pelvis"]
    return parts, regions, L


def picture(v: np.ndarray, parts: np.ndarray, path: Path, size: int = 640) -> None:
    """Front view (from +z: the subject's left, +x, is on the image right) and left-side view."""
    import cv2

    H = v[:, 1].max()
    canvas = np.full((size, 2 * size, 3), 255, np.uint8)
    s = 0.92 * size / (v[:, 0].max() - v[:, 0].min())
    # (horizontal axis, its sign, depth axis): camera at +z, then camera at +x.
    for k, (ui, usign, depth_axis) in enumerate(((0, 1, 2), (2, -1, 0))):
        order = np.argsort(v[:, depth_axis])  # far first, near points drawn last
        u = (usign * v[order, ui] * s + size / 2 + k * size).astype(int)
        w = (size / 2 + (H / 2 - v[order, 1]) * s).astype(int)
        col = PALETTE[parts[order]][:, ::-1]
        for uu, ww, c in zip(u, w, col):
            cv2.circle(canvas, (int(uu), int(ww)), 2, tuple(int(t) for t in c), -1)
    cv2.putText(canvas, "front: subject's left on image right | side: from subject's left", (8, 20),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.imwrite(str(path), canvas)


def check_tables(v: np.ndarray, parts: np.ndarray) -> None:
    """Every body part present; Left_* at +x and Right_* at -x (the subject faces +z)."""
    from hcdata.body import BODY_CLASSES

    missing = [c for c in BODY_CLASSES if not (parts == c).any()]
    if missing:
        raise ValueError(f"parts missing from the table: {missing}")
    for n, i in CLASS_ID.items():
        if n.startswith(("Left_", "Right_")) and (parts == i).any():
            x = v[parts == i, 0]
            wrong = float(((x < 0) if n.startswith("Left_") else (x > 0)).mean())
            if wrong > 0.01:
                raise ValueError(f"{n}: {wrong:.1%} of its vertices on the wrong side")


def anny_tables(out: Path, png: Path | None) -> None:
    """parts_anny.npy / regions_anny.npy from Anny's strongest skinning bone per vertex."""
    import torch

    from hcdata.body.anny import AnnyModel, part_tables

    m = AnnyModel.load()
    with torch.no_grad():
        v, _ = m.forward(torch.zeros(m.n_pose, 3), torch.zeros(m.n_shape))
    v = v.numpy()
    parts, regions = part_tables(m)
    check_tables(v, parts)
    np.save(out / "parts_anny.npy", parts)
    np.save(out / "regions_anny.npy", regions)
    counts = {n: int((parts == i).sum()) for n, i in CLASS_ID.items() if (parts == i).any()}
    print("anny", len(v), counts, "regions", np.bincount(regions).tolist())
    if png:
        png.mkdir(parents=True, exist_ok=True)
        picture(v - [0, v[:, 1].min(), 0], parts, png / "parts_anny.png")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--body-dir", type=Path, default=ROOT / "tests" / "data" / "body")
    ap.add_argument("--out", type=Path, default=ROOT / "hcdata" / "body" / "data")
    ap.add_argument("--png", type=Path, default=None, help="also write check pictures here")
    ap.add_argument("--anny", action="store_true", help="only the Anny tables (from its skinning bones)")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    if a.anny:
        return anny_tables(a.out, a.png)
    for kind, name in TEMPLATES.items():
        v, f = read_obj_vertices_faces(a.body_dir / name)
        parts, regions, L = label(v, f)
        np.save(a.out / f"parts_{kind}.npy", parts)
        np.save(a.out / f"regions_{kind}.npy", regions)
        counts = {n: int((parts == i).sum()) for n, i in CLASS_ID.items() if (parts == i).any()}
        print(kind, len(v), {k: round(float(x), 3) for k, x in L.items()}, counts)
        if a.png:
            a.png.mkdir(parents=True, exist_ok=True)
            picture(v, parts, a.png / f"parts_{kind}.png")


if __name__ == "__main__":
    main()
