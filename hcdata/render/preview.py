"""Contact sheets: one PNG with a row per view and a column per pass."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from hcdata import classes, format as fmt
from hcdata.renders import RenderedScan, load_scan


def visualize(pass_name: str, img: np.ndarray) -> np.ndarray:
    """A decoded pass -> H×W×3 uint8 picture."""
    if pass_name in ("rgb", "rgb_lit"):
        return img
    if pass_name == "alpha":
        return np.repeat(img[..., None], 3, -1)
    if pass_name in ("depth", "body_depth"):
        fg = img > 0
        out = np.zeros(img.shape + (3,), np.uint8)
        if fg.any():
            lo, hi = img[fg].min(), img[fg].max()
            t = (img - lo) / max(hi - lo, 1e-6)
            col = cv2.applyColorMap(np.uint8(255 * (1 - t)), cv2.COLORMAP_VIRIDIS)[..., ::-1]
            out[fg] = col[fg]
        return out
    if pass_name in ("normal", "body_normal"):
        fg = np.linalg.norm(img, axis=-1) > 0
        return np.where(fg[..., None], np.uint8(np.clip((img + 1) * 127.5, 0, 255)), 0).astype(np.uint8)
    if pass_name in ("parts", "labels", "prior", "gt_labels"):
        return classes.colorize(img)
    if pass_name == "face_id":
        # neighbouring triangles get unrelated colours: a multiplicative (Knuth) hash of the id
        h = img.astype(np.uint32) * np.uint32(2654435761)
        out = np.stack([(h >> 8) & 255, (h >> 16) & 255, (h >> 24) & 255], -1).astype(np.uint8)
        out[img == 0] = 0
        return out
    raise KeyError(pass_name)


def contact_sheet(scan: RenderedScan, views: list[str] | None = None, cell: int = 128,
                  passes: list[str] | None = None) -> np.ndarray:
    views = views or scan.view_names
    passes = list(passes or scan.passes)
    labelled = set(scan.labelled_views())
    if labelled and "labels" not in passes:
        passes.append("labels")
    header = 18
    sheet = np.full((header + len(views) * cell, 110 + len(passes) * cell, 3), 255, np.uint8)
    for j, p in enumerate(passes):
        cv2.putText(sheet, p, (110 + j * cell + 4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    for i, v in enumerate(views):
        y = header + i * cell
        cv2.putText(sheet, v, (4, y + cell // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        for j, p in enumerate(passes):
            if p == "labels":
                lab = scan.labels(v)
                if lab is None:
                    continue
                pic = visualize("labels", lab)
            else:
                pic = visualize(p, scan.read(v, p))
            sheet[y:y + cell, 110 + j * cell:110 + (j + 1) * cell] = cv2.resize(
                pic, (cell, cell), interpolation=cv2.INTER_AREA)
    return sheet


def default_views(scan: RenderedScan, per_tier: int = 4) -> list[str]:
    """A few evenly spaced views of each tier."""
    out = []
    for tier in dict.fromkeys(c.tier for c in scan.cameras):
        names = [c.name for c in scan.cameras if c.tier == tier]
        step = max(1, len(names) // per_tier)
        out += names[::step][:per_tier]
    return out


def write_preview(scan_dir: Path, out: Path | None = None, all_views: bool = False,
                  cell: int = 128) -> Path:
    scan = load_scan(scan_dir)
    views = None if all_views else default_views(scan)
    out = Path(out) if out else Path(scan_dir) / "preview.png"
    fmt.write_png(out, contact_sheet(scan, views, cell))
    return out
