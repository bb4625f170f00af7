"""Label sets of a rendered scan, by name: a folder of per-view maps (``labels``,
``labels_fused``) or a uint8 class pass (``gt_labels``, ``parts``, ``prior``)."""
from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from hcdata import format as fmt
from hcdata import publish
from hcdata.edits import stale_fused, stale_labels
from hcdata.renders import RenderedScan

from .surface import LabelsError, check_label_map

FUSED_DIR = fmt.FUSED_LABELS_DIR
CLASS_PASSES = ("gt_labels", "parts", "prior")  # render passes that hold class ids
_NAME = re.compile(r"^[a-z][a-z0-9_]{0,63}$")


def json_safe(obj):
    """NaN (a view without labelled pixels, a set with nothing to compare) -> null: JSON has no NaN."""
    if isinstance(obj, float):
        return None if math.isnan(obj) else obj
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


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
    why = fmt.folder_problem(d)
    if why:  # a set that is there but cannot be read is an error, not an absent set
        raise LabelsError(why)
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
    check_fresh(scan, name)
    why = fmt.folder_problem(scan.path / name)
    if why:
        raise LabelsError(why)
    out = {}
    publish.recover(scan.path, name)  # a fusion killed mid-swap (hcdata.publish)
    with publish.scan_lock(scan.path, f"reading {name}", shared=True):  # never half of a swap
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


def check_fresh(scan: RenderedScan, name: str) -> None:
    """``labels`` and ``labels_fused`` (fused from labels/) must hold every edit the labeller
    acknowledged (hcdata.edits): LabelsError in one line otherwise."""
    if name in (fmt.LABELS_DIR, FUSED_DIR):
        why = stale_labels(scan.path) or (stale_fused(scan.path) if name == FUSED_DIR else None)
        if why:
            raise LabelsError(why)


def check_complete(scan: RenderedScan, name: str = FUSED_DIR, folder: Path | None = None) -> None:
    """The label-set contract of ``labels_fused``: one valid map (uint8, the view's size, ids in
    0..27 or 255) for every camera of the scan. LabelsError naming the first gap otherwise.
    ``folder``: check that folder instead of ``<scan>/<name>`` (a set about to be published)."""
    d = Path(folder) if folder is not None else scan.path / name
    missing = [v for v in scan.view_names if not (d / f"{v}.png").is_file()]
    if missing:
        raise LabelsError(f"{scan.path / name}: incomplete label set: {len(missing)} of "
                          f"{len(scan.view_names)} views have no map ({', '.join(missing[:3])}"
                          f"{', ...' if len(missing) > 3 else ''}); run hcdata labels fuse again")
    for v in scan.view_names:
        cam = scan.camera(v)
        try:
            img = fmt.read_png(d / f"{v}.png")
        except fmt.FormatError as e:
            raise LabelsError(str(e)) from None
        check_label_map(scan.path / name / f"{v}.png", img, (cam.height, cam.width))
