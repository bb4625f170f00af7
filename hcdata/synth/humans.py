"""Licence-free synthetic clothed humans for the demo and the tests.

Each sample is a body template (SMPL/SMPL-X topology, hcdata/synth/templates, CC BY 4.0) posed from
T-pose into an A-pose, with displacement "clothing" (shirt, trousers or shorts, shoes, hair),
vertex colours with some texture, and ground-truth per-vertex Sapiens labels. The undisplaced
posed body is written beside it as the pre-fitted body mesh, so a sample exercises the generic
scan layout with a body prior. One sample in three is written as a textured OBJ (+ .mtl + PNG,
like THuman), the rest as PLY with vertex colours (like 2K2K); some are in centimetres.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from hcdata.classes import CLASS_ID as C
from hcdata.format import atomic_write_bytes

TEMPLATES = Path(__file__).with_name("templates")
TEMPLATE_NAMES = ("smpl_male", "smpl_female", "smplx_neutral")


def load_template(name: str) -> dict:
    with np.load(TEMPLATES / f"{name}.npz") as z:
        t = {k: z[k] for k in z.files}
    t["topology"] = "smplx" if name.startswith("smplx") else "smpl"
    return t


def template_parts(topology: str) -> np.ndarray:
    from hcdata.body import part_table

    return part_table(topology)


def _smooth(values: np.ndarray, faces: np.ndarray, iters: int) -> np.ndarray:
    """Average a per-vertex field over one-ring neighbours (via faces), ``iters`` times."""
    n = len(values)
    for _ in range(iters):
        acc = np.zeros_like(values, dtype=np.float64)
        cnt = np.zeros(n)
        for a in range(3):
            for b in range(3):
                np.add.at(acc, faces[:, a], values[faces[:, b]])
                np.add.at(cnt, faces[:, a], 1)
        values = acc / np.maximum(cnt, 1)[:, None] if values.ndim == 2 else acc / np.maximum(cnt, 1)
    return values


def _normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    from hcdata.render.shading import vertex_normals

    return vertex_normals(v, f)


def lower_arms(v: np.ndarray, parts: np.ndarray, angle_deg: float) -> np.ndarray:
    """T-pose -> A-pose: rotate each arm down about its shoulder with a smooth blend zone."""
    out = v.copy()
    for side, sign in (("Left", 1.0), ("Right", -1.0)):
        arm = np.isin(parts, [C[f"{side}_Upper_Arm"], C[f"{side}_Lower_Arm"], C[f"{side}_Hand"]])
        ua = v[parts == C[f"{side}_Upper_Arm"]]
        px = ua[:, 0].min() if sign > 0 else ua[:, 0].max()
        py = np.median(ua[:, 1])
        # blend from 4 cm inside the shoulder to 6 cm outside, upper body only
        t = np.clip((sign * (v[:, 0] - px) + 0.04) / 0.10, 0.0, 1.0)
        w = t * t * (3 - 2 * t)
        w[v[:, 1] < py - 0.25] = 0.0
        w[arm & (sign * (v[:, 0] - px) > 0.06)] = 1.0
        a = -sign * np.radians(angle_deg) * w
        dx, dy = v[:, 0] - px, v[:, 1] - py
        sel = w > 0
        out[sel, 0] = px + np.cos(a[sel]) * dx[sel] - np.sin(a[sel]) * dy[sel]
        out[sel, 1] = py + np.sin(a[sel]) * dx[sel] + np.cos(a[sel]) * dy[sel]
    return out


def dress(v: np.ndarray, f: np.ndarray, parts: np.ndarray, rng: np.random.Generator):
    """Displace clothing/hair/shoes outward; return (scan vertices, labels, colours)."""
    labels = parts.copy()
    long_sleeves, shorts = rng.random() < 0.5, rng.random() < 0.35
    shirt = np.isin(parts, [C["Torso"], C["Left_Upper_Arm"], C["Right_Upper_Arm"]]
                    + ([C["Left_Lower_Arm"], C["Right_Lower_Arm"]] if long_sleeves else []))
    legs = [C["Left_Upper_Leg"], C["Right_Upper_Leg"]] + ([] if shorts else [C["Left_Lower_Leg"], C["Right_Lower_Leg"]])
    pants = np.isin(parts, legs)
    head = parts == C["Face_Neck"]
    top = v[head, 1].max()
    cz = np.median(v[head, 2])
    hair = head & ((v[:, 1] > top - 0.07) | ((v[:, 2] < cz - 0.01) & (v[:, 1] > top - 0.17)))
    labels[shirt] = C["Upper_Clothing"]
    labels[pants] = C["Lower_Clothing"]
    labels[hair] = C["Hair"]
    for side in ("Left", "Right"):
        labels[parts == C[f"{side}_Foot"]] = C[f"{side}_Shoe"]
    offset = np.zeros(len(v))
    offset[shirt] = rng.uniform(0.008, 0.018)
    offset[pants] = rng.uniform(0.010, 0.022)
    offset[hair] = rng.uniform(0.012, 0.025)
    offset[np.isin(labels, [C["Left_Shoe"], C["Right_Shoe"]])] = 0.012
    offset = _smooth(offset, f, 2)
    scan_v = v + _normals(v, f) * offset[:, None]

    skin = rng.uniform([150, 100, 70], [240, 200, 170])
    palette = {C["Upper_Clothing"]: rng.uniform(20, 235, 3), C["Lower_Clothing"]: rng.uniform(20, 200, 3),
               C["Hair"]: rng.uniform(10, 90, 3), C["Left_Shoe"]: rng.uniform(10, 120, 3)}
    palette[C["Right_Shoe"]] = palette[C["Left_Shoe"]]
    col = np.tile(skin, (len(v), 1))
    for cls, c in palette.items():
        col[labels == cls] = c
    stripes = 0.5 + 0.5 * np.sin(v[:, 1] * rng.uniform(30, 60))
    col[labels == C["Upper_Clothing"]] *= (0.75 + 0.25 * stripes[labels == C["Upper_Clothing"]])[:, None]
    col *= rng.uniform(0.92, 1.0, (len(v), 1))
    return scan_v, labels, np.clip(col, 0, 255).astype(np.uint8)


def make_human(seed: int, template: str | None = None) -> dict:
    rng = np.random.default_rng(seed)
    name = template or TEMPLATE_NAMES[seed % len(TEMPLATE_NAMES)]
    t = load_template(name)
    parts = template_parts(t["topology"])
    v = t["vertices"].astype(np.float64)
    v = lower_arms(v, parts, rng.uniform(35, 65))
    scan_v, labels, colors = dress(v, t["faces"], parts, rng)
    height = rng.uniform(1.55, 1.9)
    s = height / (v[:, 1].max() - v[:, 1].min())
    units = 100.0 if rng.random() < 0.3 else 1.0  # some samples in centimetres
    shift = rng.uniform(-0.3, 0.3, 3) * np.array([1, 0, 1])
    to_src = lambda x: (x * s + shift) * units  # noqa: E731
    return {"name": name, "topology": t["topology"], "faces": t["faces"], "uv": t.get("uv"),
            "face_uv": t.get("face_uv"), "scan_vertices": to_src(scan_v), "body_vertices": to_src(v),
            "labels": labels, "colors": colors, "body_parts": parts, "units": units}


def _obj_text(v: np.ndarray, f: np.ndarray, uv=None, face_uv=None, mtl: str | None = None) -> str:
    lines = [f"mtllib {mtl}.mtl", "usemtl material0"] if mtl else []
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v]
    if uv is not None:
        lines += [f"vt {a:.6f} {b:.6f}" for a, b in uv]
        lines += [f"f {a+1}/{p+1} {b+1}/{q+1} {c+1}/{r+1}" for (a, b, c), (p, q, r) in zip(f, face_uv)]
    else:
        lines += [f"f {a+1} {b+1} {c+1}" for a, b, c in f]
    return "\n".join(lines) + "\n"


def _bake_texture(h: dict, size: int = 1024) -> np.ndarray:
    """Paint each UV triangle with its vertices' mean colour (a texture atlas for the OBJ)."""
    tex = np.full((size, size, 3), 128, np.uint8)
    uvpix = np.stack([h["uv"][:, 0] * size, (1 - h["uv"][:, 1]) * size], -1)
    fcol = h["colors"][h["faces"]].mean(1)
    for k, tri in enumerate(h["face_uv"]):
        cv2.fillConvexPoly(tex, np.round(uvpix[tri] * 16).astype(np.int32), fcol[k].tolist(),
                           lineType=cv2.LINE_8, shift=4)
    return tex


def write_human(out_dir: Path, scan_id: str, h: dict, textured: bool) -> Path:
    import trimesh

    d = Path(out_dir) / scan_id
    d.mkdir(parents=True, exist_ok=True)
    if textured and h["uv"] is not None:
        ok, png = cv2.imencode(".png", _bake_texture(h)[..., ::-1])
        atomic_write_bytes(d / "material0.png", png.tobytes())
        atomic_write_bytes(d / "material0.mtl", b"newmtl material0\nKd 1 1 1\nKs 0.4 0.4 0.4\nmap_Kd material0.png\n")
        atomic_write_bytes(d / f"{scan_id}.obj", _obj_text(h["scan_vertices"], h["faces"], h["uv"],
                                                           h["face_uv"], "material0").encode())
    else:
        m = trimesh.Trimesh(h["scan_vertices"], h["faces"], vertex_colors=h["colors"], process=False)
        atomic_write_bytes(d / f"{scan_id}.ply", m.export(file_type="ply"))
    atomic_write_bytes(d / "body.obj", _obj_text(h["body_vertices"], h["faces"]).encode())
    buf = __import__("io").BytesIO()
    np.save(buf, h["labels"].astype(np.uint8))
    atomic_write_bytes(d / "gt_parts.npy", buf.getvalue())
    return d


def write_samples(out_dir: Path, count: int, seed: int = 0) -> list[Path]:
    return [write_human(out_dir, f"synth_{seed:03d}_{i:03d}", make_human(seed * 1000 + i), textured=(i % 3 == 2))
            for i in range(count)]
