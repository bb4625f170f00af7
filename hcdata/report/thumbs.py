"""Row thumbnails: the first view's row of the scan's contact sheet (rgb, parts, labels side by
side, the passes hcdata/render/preview.py draws, with its colours), resized once and written to
``<report>/thumbs/<id>.png``. Re-made only when the scan's files change (the row cache in
collect.py decides).

Class maps are decimated with nearest-neighbour before they are coloured (exact ids, no mixing):
colouring costs 14.3 ms on a 512² map and 0.21 ms on 64² (measured), and the full contact sheet
colours first, then resizes.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from hcdata import format as fmt
from hcdata.render.preview import visualize

THUMB_CELL = 64
THUMB_PASSES = ("rgb", "parts")  # + labels (fused, else manual) when the scan has them


def _cell(pass_name: str, img: np.ndarray) -> np.ndarray:
    if pass_name in ("parts", "labels"):
        step = max(1, min(img.shape[:2]) // THUMB_CELL)
        img = img[step // 2::step, step // 2::step]
        return cv2.resize(visualize(pass_name, img), (THUMB_CELL, THUMB_CELL), interpolation=cv2.INTER_NEAREST)
    return cv2.resize(visualize(pass_name, img), (THUMB_CELL, THUMB_CELL), interpolation=cv2.INTER_AREA)


def write_thumb(scan_dir: Path, meta: dict, out_dir: Path, problems: list[str]) -> str | None:
    """Write the thumbnail; its path relative to out_dir, or None (the reason goes to problems)."""
    try:
        view = meta["cameras"][0]["name"]
        cells = [_cell(p, fmt.decode(p, fmt.read_png(fmt.pass_path(scan_dir, p, view))))
                 for p in THUMB_PASSES if p in meta["passes"]]
        for d in ("labels_fused", "labels"):
            lab = Path(scan_dir) / d / f"{view}.png"
            if lab.is_file():
                cells.append(_cell("labels", fmt.read_png(lab)))
                break
        rel = f"thumbs/{meta['scan_id']}.png"
        fmt.write_png(out_dir / rel, np.concatenate(cells, axis=1))
        return rel
    except (fmt.FormatError, KeyError, IndexError, ValueError, OSError, cv2.error) as e:
        problems.append(f"thumbnail: {str(e).splitlines()[0]}")
        return None
