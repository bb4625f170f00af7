"""Label sets of a rendered scan, by name: a folder of per-view maps (``labels``,
``labels_fused``) or a uint8 class pass (``gt_labels``, ``parts``, ``prior``)."""
from __future__ import annotations

import re

import numpy as np

from hcdata import format as fmt
from hcdata.renders import RenderedScan

from .surface import LabelsError, check_label_map

FUSED_DIR = fmt.FUSED_LABELS_DIR
CLASS_PASSES = ("gt_labels", "parts", "prior")  # render passes that hold class ids
_NAME = re.compile(r"^[a-z][a-z0-9_]{0,63}$")


def check_name(name: str) -> str:
    """Set names come from the command line: a plain folder name, never a path."""
    if not _NAME.match(name):
        raise LabelsError(f"label set {name!r}: expected a folder name like labels or labels_fused")
    return name


def available(scan: RenderedScan, name: str) -> bool:
    check_name(name)
    if name in CLASS_PASSES:
        return name in scan.passes
    d = scan.path / name
    return d.is_dir() and any((d / f"{v}.png").is_file() for v in scan.view_names)


def read_set(scan: RenderedScan, name: str) -> dict[str, np.ndarray]:
    """view -> H×W uint8 class ids (255 = unlabelled) for the views the set has."""
    check_name(name)
    if name in CLASS_PASSES:
        if name not in scan.passes:
            raise LabelsError(f"{scan.path / fmt.META_FILE}: pass {name!r} was not rendered")
        views = scan.view_names
        return {v: check_label_map(fmt.pass_path(scan.path, name, v), scan.read(v, name),
                                   (scan.camera(v).height, scan.camera(v).width)) for v in views}
    out = {}
    for v in scan.view_names:
        p = scan.path / name / f"{v}.png"
        if p.is_file():
            cam = scan.camera(v)
            try:
                img = fmt.read_png(p)
            except fmt.FormatError as e:
                raise LabelsError(str(e)) from None
            out[v] = check_label_map(p, img, (cam.height, cam.width))
    return out
