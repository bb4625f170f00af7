"""Inference: one or a few posed images -> semantic Gaussians (.ply) + novel-view renders (PNG).

    from hcmodel.infer import infer
    infer("runs/demo", out_dir="out", from_renders="renders/0001", views=["full_000"])
    infer("runs/demo", out_dir="out", images=["me.png"], cameras="full_000")

Inputs: PNG images (RGBA: the alpha masks the subject onto black, as in training; RGB: assumed
already on black), cameras from a preset (names of the default rig's full-body tier:
``full_000`` = front, ``full_006`` = back, azimuth 30° per index, radius 2.8, fov 39.6°, looking
at the origin) or a JSON file (a renders meta.json, or a list of {K, w2c, width, height}
in OpenCV convention), optional body-normal PNGs (8 or 16 bit, value -> [-1, 1] linearly, in
the config's ``data.normal_space``; default camera space x right, y down, z forward).
``from_renders`` takes the images, cameras and body prior from a rendered scan folder instead,
and scores the novel views against its ground truth.
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from .cameras import intrinsics, look_at_w2c
from .data import make_prior, resize_images, scale_intrinsics

RIG_RADIUS, RIG_FOV_DEG, RIG_VIEWS = 2.8, 39.6, 12


def preset_camera(name: str, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(K, w2c) of a full-body-tier view of the default rig at ``size``² (nominal radius)."""
    tier, _, idx = name.partition("_")
    if tier != "full" or not idx.isdigit():
        raise ValueError(f"camera preset {name!r}: use full_000 .. full_{RIG_VIEWS - 1:03d} "
                         f"(other tiers depend on the subject's joints: pass a cameras JSON)")
    az = math.radians(360.0 * int(idx) / RIG_VIEWS)
    eye = (RIG_RADIUS * math.sin(az), 0.0, RIG_RADIUS * math.cos(az))
    focal = (size / 2) / math.tan(math.radians(RIG_FOV_DEG) / 2)
    return intrinsics(focal, size, size), look_at_w2c(eye)


def load_cameras_json(path: str | os.PathLike) -> list[dict]:
    data = json.loads(Path(path).read_text())
    cams = data["cameras"] if isinstance(data, dict) else data
    return [{"name": c.get("name", f"cam_{i:03d}"), "K": np.asarray(c["K"], np.float64),
             "w2c": np.asarray(c["w2c"], np.float64), "width": int(c["width"]),
             "height": int(c["height"])} for i, c in enumerate(cams)]


def read_image(path: str | os.PathLike) -> np.ndarray:
    """RGB float [H,W,3] in [0,1]; an alpha channel multiplies the colour (black background)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileNotFoundError(f"{path}: missing or unreadable image")
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    img = img.astype(np.float32) / scale
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, -1)
    rgb = img[..., 2::-1] if img.shape[-1] >= 3 else img
    if img.shape[-1] == 4:
        rgb = rgb * img[..., 3:4]
    return np.ascontiguousarray(rgb[..., :3])


def read_normal_png(path: str | os.PathLike) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileNotFoundError(f"{path}: missing or unreadable body-normal image")
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    n = img[..., 2::-1][..., :3].astype(np.float32) / scale * 2 - 1
    n[np.abs(img[..., :3].astype(np.float32)).sum(-1) == 0] = 0   # black = no body
    return n


def _square(x: torch.Tensor) -> torch.Tensor:
    """Pad [n,C,H,W] to a centred square with zeros (keeps the pixel grid, K shifts)."""
    H, W = x.shape[-2:]
    if H == W:
        return x
    S = max(H, W)
    out = x.new_zeros(*x.shape[:-2], S, S)
    top, left = (S - H) // 2, (S - W) // 2
    out[..., top:top + H, left:left + W] = x
    return out


def _png(path: Path, rgb: torch.Tensor) -> None:
    from hcdata.format import write_png
    write_png(path, (rgb.clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255).round().astype(np.uint8))


@torch.no_grad()
def infer(ckpt: str | os.PathLike, out_dir: str | os.PathLike, images: list[str] = (),
          cameras: str | None = None, body_normals: list[str] = (),
          from_renders: str | os.PathLike | None = None, views: list[str] = (),
          resolution: int | None = None, overrides: list[str] = (), device: str = "auto",
          log=print) -> dict:
    """Write gaussians.ply, novel/rgb_*.png, novel/seg_*.png, novel/sheet.png, infer.json."""
    from hcdata.classes import colorize
    from .checkpoint import load_model
    from .ply import gaussian_arrays, write_ply
    from .metrics import psnr
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    model, cfg, ck = load_model(ckpt, overrides, device=device)
    S = int(resolution or cfg.train.stages[-1].resolution)
    k_v = cfg.data.k_v
    novel_cams, gt = [], []

    if from_renders is not None:
        from hcdata.renders import load_scan
        scan = load_scan(from_renders)
        views = list(views) or list(cfg.data.eval_input_views[:k_v])
        cams = [scan.camera(v) for v in views]
        H, W = cams[0].height, cams[0].width
        rgb = torch.from_numpy(np.stack([scan.read(v, "rgb") for v in views])).permute(0, 3, 1, 2).float() / 255
        K = scale_intrinsics(torch.from_numpy(np.stack([c.K for c in cams])).float(), (H, W), (S, S))
        w2c = torch.from_numpy(np.stack([c.w2c for c in cams])).float()
        pp = {"normal": "body_normal", "depth": "body_depth", "coords": "body_depth"}.get(cfg.model.body_prior)
        raw = None
        if pp is not None and pp in scan.passes:
            raw = torch.from_numpy(np.stack([scan.read(v, pp) for v in views]))
        prior = make_prior(cfg, raw, K, w2c, S)
        images_t = resize_images(rgb, S)
        for c in scan.cameras:
            if c.tier == "full" and c.name not in views:
                novel_cams.append((c.name, scale_intrinsics(torch.from_numpy(c.K).float(), (c.height, c.width), (S, S)),
                                   torch.from_numpy(c.w2c).float()))
                gt.append(resize_images(torch.from_numpy(scan.read(c.name, "rgb")).permute(2, 0, 1)[None].float() / 255, S)[0])
    else:
        if not images:
            raise ValueError("give input images or --from-renders")
        imgs = [torch.from_numpy(read_image(p)).permute(2, 0, 1) for p in images]
        sizes = [tuple(i.shape[-2:]) for i in imgs]
        if cameras is None:
            cameras = ",".join(["full_000", "full_006", "full_003", "full_009"][:len(imgs)])
        if str(cameras).endswith(".json"):
            cj = load_cameras_json(cameras)
            if len(cj) < len(imgs):
                raise ValueError(f"{cameras}: {len(cj)} cameras for {len(imgs)} images")
            Ks, w2cs = [], []
            for (h, w), c in zip(sizes, cj):
                Kc = torch.from_numpy(c["K"]).float().clone()
                s_ = max(h, w)
                Kc[0, 2] += (s_ - w) // 2
                Kc[1, 2] += (s_ - h) // 2
                Ks.append(scale_intrinsics(Kc, (s_, s_), (S, S)))
                w2cs.append(torch.from_numpy(c["w2c"]).float())
            K, w2c = torch.stack(Ks), torch.stack(w2cs)
        else:
            names = [n.strip() for n in str(cameras).split(",")]
            if len(names) < len(imgs):
                raise ValueError(f"camera preset {cameras!r}: {len(names)} names for {len(imgs)} images")
            pcs = [preset_camera(n, S) for n in names[:len(imgs)]]
            K, w2c = torch.stack([p[0] for p in pcs]), torch.stack([p[1] for p in pcs])
        images_t = torch.cat([resize_images(_square(i[None]), S) for i in imgs])
        raw = None
        if body_normals:
            if len(body_normals) != len(imgs):
                raise ValueError("give one --body-normal per input image")
            if cfg.model.body_prior != "normal":
                raise ValueError(f"--body-normal given but the model's body prior is {cfg.model.body_prior!r}")
            nrm = torch.cat([resize_images(_square(torch.from_numpy(read_normal_png(p)).permute(2, 0, 1)[None]), S)
                             for p in body_normals])
            prior = nrm if cfg.data.normal_space == "camera" else nrm  # given in the config's space
        else:
            if cfg.model.prior_channels:
                log(f"NOTE: the model takes a {cfg.model.body_prior} body prior and none was given: "
                    f"zeros (no body) are used; results degrade (pass --body-normal).")
            prior = make_prior(cfg, raw, K, w2c, S)
        novel_cams = [(f"full_{i:03d}", *preset_camera(f"full_{i:03d}", S)) for i in range(RIG_VIEWS)]

    if images_t.shape[0] != k_v:
        log(f"NOTE: the model was trained with k_v={k_v} input views; running with {images_t.shape[0]}.")
    t0 = time.perf_counter()
    dev = torch.device(device)
    prior_in = prior[None].to(dev) if prior.shape[1] else None
    out = model(images_t[None].to(dev), K[None].to(dev), w2c[None].to(dev), prior_in)
    t_rec = time.perf_counter() - t0
    g = out.gaussians
    logits_g = model.semantic_head.classifier(g.features[0].float())
    keep = g.opacities[0] >= cfg.model.min_opacity
    cols = gaussian_arrays(g.means[0][keep], g.quats[0][keep], g.scales[0][keep], g.opacities[0][keep],
                           g.sh[0][keep], g.features[0][keep], logits_g.argmax(-1)[keep])
    out_dir = Path(out_dir)
    ply = write_ply(out_dir / "gaussians.ply", cols)

    nK = torch.stack([c[1] for c in novel_cams])[None].to(dev)
    nW = torch.stack([c[2] for c in novel_cams])[None].to(dev)
    rgbs, segs = [], []
    for i in range(0, nK.shape[1], 4):
        r = g.render(nK[:, i:i + 4], nW[:, i:i + 4], S, S, min_opacity=cfg.model.min_opacity)
        rgbs.append(r["rgb"][0])
        segs.append(model.semantic_head(r["features"])["logits"][0].argmax(1))
    rgbs, segs = torch.cat(rgbs), torch.cat(segs)
    novel = out_dir / "novel"
    seg_imgs = []
    for (name, _, _), rgb, seg in zip(novel_cams, rgbs, segs):
        _png(novel / f"rgb_{name}.png", rgb)
        sc = torch.from_numpy(colorize(seg.cpu().numpy().astype(np.uint8))).permute(2, 0, 1).float() / 255
        seg_imgs.append(sc)
        _png(novel / f"seg_{name}.png", sc)
    sheet = [torch.cat(list(rgbs.cpu()), 2), torch.cat(seg_imgs, 2)]
    if gt:
        sheet.insert(0, torch.cat(gt, 2))
    _png(novel / "sheet.png", torch.cat(sheet, 1))
    for i, img in enumerate(images_t):
        _png(out_dir / f"input_{i}.png", img)
    result = {"ply": str(ply), "n_gaussians": int(keep.sum()), "n_dropped": int((~keep).sum()),
              "novel_dir": str(novel), "views": [c[0] for c in novel_cams], "resolution": S,
              "reconstruct_s": t_rec, "checkpoint_step": int(ck["step"])}
    if gt:
        p = psnr(rgbs.cpu().clamp(0, 1), torch.stack(gt))
        result["psnr_per_view"] = dict(zip(result["views"], [float(v) for v in p]))
        result["psnr"] = float(p.mean())
    (out_dir / "infer.json").write_text(json.dumps(result, indent=1))
    return result
