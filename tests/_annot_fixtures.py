"""Fixtures for the annotation tests: a ray-cast toy scan and tiny SAM-shaped ONNX models.

Toy scan (normalized units, +Y up, OpenCV cameras on a ring looking at the origin):
  torso sphere (Torso), head sphere (Face_Neck), a left-hand sphere in front of the torso on +Z
  (Left_Hand; hidden from the camera at azimuth 180), and a hat sphere on the head whose pixels
  have no body part (parts = 255), like hair or loose clothing.

Tiny models: the official SAM decoder I/O (image_embeddings, point_coords, point_labels,
mask_input, has_mask_input, orig_im_size -> masks, iou_predictions, low_res_masks) whose masks
are discs around the positive points (minus discs around negative points) in SAM's 1024 frame,
so tests can check coordinate scaling; encoders that average-pool the normalized input so tests
can check preprocessing. SAM2-shaped twins (samexporter names) too.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hcdata import format as fmt
from hcdata.classes import CLASS_ID
from hcdata.geometry import intrinsics, invert_rigid, look_at, pixel_rays

# ---------------------------------------------------------------- toy scan
TORSO, HEAD, HAND, HAT = CLASS_ID["Torso"], CLASS_ID["Face_Neck"], CLASS_ID["Left_Hand"], 255
SPHERES = [  # centre, radius, part id, albedo
    ((0.0, -0.2, 0.0), 0.5, TORSO, (40, 150, 60)),
    ((0.0, 0.55, 0.0), 0.25, HEAD, (225, 180, 150)),
    ((0.0, -0.2, 0.72), 0.14, HAND, (200, 60, 200)),
    ((0.0, 0.82, 0.0), 0.13, HAT, (240, 230, 20)),
]
RADIUS, FOV = 2.8, 45.0


def toy_camera(az_deg: float, size: int, fov: float = FOV):
    a = np.radians(az_deg)
    eye = RADIUS * np.array([np.sin(a), 0.0, np.cos(a)])
    return intrinsics(fov, size, size), look_at(eye, np.zeros(3))


def raycast(K, w2c, size: int):
    """depth (camera z), part ids, rgb for the toy spheres."""
    c2w = invert_rigid(w2c)
    d_cam = pixel_rays(K, size, size).reshape(-1, 3)  # z = 1, so the ray parameter is camera z
    d = d_cam @ c2w[:3, :3].T
    o = c2w[:3, 3]
    best = np.full(len(d), np.inf)
    idx = np.full(len(d), -1)
    for i, (c, r, _p, _col) in enumerate(SPHERES):
        oc = o - np.asarray(c)
        a = (d * d).sum(1)
        b = 2 * d @ oc
        cc = oc @ oc - r * r
        disc = b * b - 4 * a * cc
        t = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
        t = np.where(t > 0, t, np.inf)
        closer = t < best
        best[closer], idx[closer] = t[closer], i
    hit = idx >= 0
    depth = np.where(hit, best, 0.0).reshape(size, size).astype(np.float32)
    parts = np.full(len(d), 255, np.uint8)
    rgb = np.zeros((len(d), 3), np.uint8)
    world = o + d * np.where(hit, best, 0)[:, None]
    checker = ((np.floor(world[:, 0] * 8) + np.floor(world[:, 1] * 8) + np.floor(world[:, 2] * 8)) % 2)
    for i, (_c, _r, p, col) in enumerate(SPHERES):
        m = idx == i
        parts[m] = p
        rgb[m] = np.clip(np.asarray(col) * (0.88 + 0.12 * checker[m, None]), 0, 255)
    return depth, parts.reshape(size, size), rgb.reshape(size, size, 3)


def texture(rgb: np.ndarray, seed: int = 3) -> np.ndarray:
    """A smooth seeded colour field times the albedo, plus grain: ambiguous colours, so GrabCut's
    k-means start (OpenCV's RNG) matters, as on real scans."""
    import cv2

    rng = np.random.default_rng(seed)
    h, w = rgb.shape[:2]
    field = cv2.resize(rng.random((12, 12, 3)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    out = rgb.astype(np.float32) * (0.55 + 0.7 * np.clip(field, 0, 1)) + rng.normal(0, 14, rgb.shape)
    return np.where(rgb.any(-1, keepdims=True), np.clip(out, 0, 255), 0).astype(np.uint8)


def make_toy_scan(renders: Path, scan_id: str = "toy", size: int = 96,
                  azimuths=(0, 90, 180, 270), textured: bool = False, narrow=()) -> Path:
    """Write a complete renders/<scan_id>/ (meta.json + rgb, alpha, depth, parts). ``narrow``:
    azimuths of extra views "near_<az>" with a 15° field of view (3.1× finer than the others)."""
    d = Path(renders) / scan_id
    cams = []
    for az, fov in [(a, FOV) for a in azimuths] + [(a, 15.0) for a in narrow]:
        name = f"{'full' if fov == FOV else 'near'}_{int(az):03d}"
        K, w2c = toy_camera(az, size, fov)
        depth, parts, rgb = raycast(K, w2c, size)
        if textured:
            rgb = texture(rgb, seed=int(az) + 3)
        alpha = np.where(depth > 0, 255, 0).astype(np.uint8)
        for p, v in (("rgb", rgb), ("alpha", alpha), ("depth", depth), ("parts", parts)):
            fmt.write_png(fmt.pass_path(d, p, name), fmt.encode(p, v))
        cams.append({"name": name, "tier": "full", "width": size, "height": size,
                     "azimuth_deg": float(az), "elevation_deg": 0.0, "K": K.tolist(),
                     "w2c": w2c.tolist()})
    meta = {"format": fmt.FORMAT_NAME, "version": fmt.FORMAT_VERSION, "scan_id": scan_id,
            "passes": ["rgb", "alpha", "depth", "parts"],
            "normalization": {"center": [0, 0, 0], "scale": 1.0,
                              "source_to_normalized": np.eye(4).tolist()},
            "cameras": cams, "rig": {}, "source": {"layout": "synthetic", "mesh": "toy"},
            "body": None, "stats": {}, "tool": {"name": "tests", "version": "0"}}
    fmt.atomic_write_json(d / fmt.META_FILE, meta)
    return d


def project_world(scan_dir: Path, view: str, X) -> tuple[float, float]:
    meta = json.loads((Path(scan_dir) / "meta.json").read_text())
    cam = next(c for c in meta["cameras"] if c["name"] == view)
    K, w2c = np.array(cam["K"]), np.array(cam["w2c"])
    p = K @ (w2c[:3, :3] @ np.asarray(X) + w2c[:3, 3])
    return float(p[0] / p[2]), float(p[1] / p[2])


# ---------------------------------------------------------------- tiny ONNX models
RADII = (48.0, 24.0, 48.0, 72.0)  # 1024-frame radius of each output (0 = single-mask token)
IOUS = (0.5, 0.6, 0.9, 0.7)  # so SAM's rule picks output 2 for one point
NEG_RADIUS = 20.0
FEEDBACK_IOU = 0.01  # iou_predictions rise by this when has_mask_input = 1


def _torch():
    import torch
    import torch.nn.functional as F
    return torch, F


def _disc_logits(torch, coords, labels, radii, shift):
    """Low-res (256²) logits: max over positive discs and the box (corners labelled 2 and 3, as
    in SAM), cut by negative discs (1024 frame)."""
    g = torch.arange(256, dtype=torch.float32) * 4.0 + 2.0  # low-res cell centres, 1024 frame
    pc = coords[0] + shift
    lab = labels[0]
    dx = g[None, None, :] - pc[:, 0, None, None]
    dy = g[None, :, None] - pc[:, 1, None, None]
    d = torch.sqrt(dx * dx + dy * dy)
    pos = (lab == 1).float()[:, None, None]
    neg = (lab == 0).float()[:, None, None]
    is0, is1 = (lab == 2).float(), (lab == 3).float()
    has_box = is0.max()
    c0 = (pc * is0[:, None]).sum(0)  # box corners (zero when there is no box)
    c1 = (pc * is1[:, None]).sum(0)
    gx, gy = g[None, :], g[:, None]
    inside = torch.minimum(torch.minimum(gx - c0[0], c1[0] - gx), torch.minimum(gy - c0[1], c1[1] - gy))
    box = inside * has_box - 1e4 * (1 - has_box)
    outs = []
    for r in radii:
        pf = torch.maximum(((r - d) * pos - 1e4 * (1 - pos)).max(0).values, box)
        nf = ((d - NEG_RADIUS) * neg + 1e4 * (1 - neg)).min(0).values
        outs.append(torch.minimum(pf, nf) / 4.0)
    return torch.stack(outs)[None]


def export_tiny_sam(out_dir: Path, preprocess: bool = False) -> tuple[Path, Path]:
    """Tiny SAM encoder + decoder with the official names; returns (encoder, decoder) paths."""
    torch, F = _torch()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    mean = torch.tensor([123.675, 116.28, 103.53])
    std = torch.tensor([58.395, 57.12, 57.375])

    class Enc(torch.nn.Module):
        def forward(self, x):
            if preprocess:  # samexporter --use-preprocess: H×W×3 float, normalize + pad in graph
                x = ((x - mean) / std).permute(2, 0, 1)
                x = F.pad(x, (0, 1024 - x.shape[-1], 0, 1024 - x.shape[-2]))[None]
            p = F.avg_pool2d(x, 16)
            return torch.cat([p] * 86, 1)[:, :256]

    class Dec(torch.nn.Module):
        def forward(self, image_embeddings, point_coords, point_labels, mask_input,
                    has_mask_input, orig_im_size):
            low = _disc_logits(torch, point_coords, point_labels, RADII, 0.5)
            # Touch every input so the exporter keeps it (tiny weights: no visible effect).
            low = low + 1e-6 * (image_embeddings.mean() + has_mask_input * mask_input.mean())
            iou = torch.tensor(IOUS)[None] + FEEDBACK_IOU * has_mask_input
            up = F.interpolate(low, size=(1024, 1024), mode="bilinear", align_corners=False)
            pre = (orig_im_size * (1024.0 / orig_im_size.max()) + 0.5).to(torch.int64)
            up = up[..., : pre[0], : pre[1]]
            hw = orig_im_size.to(torch.int64)
            masks = F.interpolate(up, size=(hw[0], hw[1]), mode="bilinear", align_corners=False)
            return masks, iou, low

    enc_p, dec_p = out_dir / "tiny_encoder.onnx", out_dir / "tiny_decoder.onnx"
    x = torch.rand(512, 384, 3) * 255 if preprocess else torch.randn(1, 3, 1024, 1024)
    torch.onnx.export(Enc(), (x,), str(enc_p), dynamo=False, opset_version=17,
                      input_names=["input_image"], output_names=["image_embeddings"],
                      dynamic_axes={"input_image": {0: "h", 1: "w"}} if preprocess else None)
    args = (torch.randn(1, 256, 64, 64), torch.rand(1, 3, 2) * 500, torch.tensor([[1.0, 0.0, -1.0]]),
            torch.zeros(1, 1, 256, 256), torch.zeros(1), torch.tensor([480.0, 640.0]))
    torch.onnx.export(Dec(), args, str(dec_p), dynamo=False, opset_version=17,
                      input_names=["image_embeddings", "point_coords", "point_labels",
                                   "mask_input", "has_mask_input", "orig_im_size"],
                      output_names=["masks", "iou_predictions", "low_res_masks"],
                      dynamic_axes={"point_coords": {1: "n"}, "point_labels": {1: "n"}})
    return enc_p, dec_p


def export_tiny_sam2(out_dir: Path) -> tuple[Path, Path]:
    """Tiny SAM2 pair with samexporter's names (decoder pads points itself, 256² masks)."""
    torch, F = _torch()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    class Enc(torch.nn.Module):
        def forward(self, image):
            return (torch.cat([F.avg_pool2d(image, 4)] * 11, 1)[:, :32],
                    torch.cat([F.avg_pool2d(image, 8)] * 22, 1)[:, :64],
                    torch.cat([F.avg_pool2d(image, 16)] * 86, 1)[:, :256])

    class Dec(torch.nn.Module):
        def forward(self, image_embed, high_res_feats_0, high_res_feats_1, point_coords,
                    point_labels, mask_input, has_mask_input):
            low = _disc_logits(torch, point_coords, point_labels, RADII[1:], 0.5)
            low = low + 1e-6 * (image_embed.mean() + high_res_feats_0.mean()
                                + high_res_feats_1.mean() + has_mask_input * mask_input.mean())
            return low, torch.tensor(IOUS[1:])[None] + FEEDBACK_IOU * has_mask_input

    enc_p, dec_p = out_dir / "sam2_encoder.onnx", out_dir / "sam2_decoder.onnx"
    torch.onnx.export(Enc(), (torch.randn(1, 3, 1024, 1024),), str(enc_p), dynamo=False,
                      opset_version=17, input_names=["image"],
                      output_names=["high_res_feats_0", "high_res_feats_1", "image_embed"])
    args = (torch.randn(1, 256, 64, 64), torch.randn(1, 32, 256, 256), torch.randn(1, 64, 128, 128),
            torch.rand(1, 2, 2) * 500, torch.tensor([[1.0, 0.0]]), torch.zeros(1, 1, 256, 256),
            torch.zeros(1))
    torch.onnx.export(Dec(), args, str(dec_p), dynamo=False, opset_version=17,
                      input_names=["image_embed", "high_res_feats_0", "high_res_feats_1",
                                   "point_coords", "point_labels", "mask_input", "has_mask_input"],
                      output_names=["masks", "iou_predictions"],
                      dynamic_axes={"point_coords": {1: "n"}, "point_labels": {1: "n"}})
    return enc_p, dec_p


def expected_disc(h: int, w: int, x: float, y: float, r1024: float, family: str = "sam") -> np.ndarray:
    """The mask the tiny decoder should give for one positive click at image point (x, y)."""
    if family == "sam":
        s = 1024.0 / max(h, w)
        sx = sy = s
    else:
        sx, sy = 1024.0 / w, 1024.0 / h
    cx, cy = ((x - 0.5) * sx + 0.5) / sx, ((y - 0.5) * sy + 0.5) / sy
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    return ((xx - cx) * sx) ** 2 + ((yy - cy) * sy) ** 2 < r1024 ** 2


def expected_box(h: int, w: int, box, family: str = "sam") -> np.ndarray:
    """The tiny decoder's mask for a box prompt (x0, y0, x1, y1) in image coordinates: low-res
    cells whose 1024-frame centre lies inside the scaled box, sampled back like the engine."""
    s = 1024.0 / max(h, w)
    sx, sy = (s, s) if family == "sam" else (1024.0 / w, 1024.0 / h)
    x0, y0, x1, y1 = ((box[0] - 0.5) * sx + 0.5, (box[1] - 0.5) * sy + 0.5,
                      (box[2] - 0.5) * sx + 0.5, (box[3] - 0.5) * sy + 0.5)
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    X, Y = xx * sx, yy * sy  # output pixel centres in the 1024 frame
    return (X > x0) & (X < x1) & (Y > y0) & (Y < y1)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))
