"""Read one finished renders scan folder for packing: validate meta.json and every file it
names, decode the PNGs into stored arrays, and hash every source file (``source_digest`` tells a
changed scan from a packed one)."""
from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from hcdata import format as fmt
from hcdata import publish
from hcdata.classes import IGNORE, NUM_CLASSES
from hcdata.format import sha256_file
from hcdata.geometry import is_rotation


class ScanInvalid(ValueError):
    """A scan folder that cannot be packed (reported and skipped)."""


@dataclass
class LoadedScan:
    scan_id: str
    meta: dict
    meta_bytes: bytes
    passes: list[str]
    views: list[str]
    tiers: list[str]
    height: int
    width: int
    K: np.ndarray
    w2c: np.ndarray
    data: dict[str, np.ndarray]  # pass -> stored [V,H,W(,C)]
    labelled: list[str]
    labels: np.ndarray | None  # [L,H,W]
    body: dict | None
    sources: dict[str, str]  # relpath -> sha256
    label_source: str | None = None  # fused | manual | auto | labels (unknown); None: no labels
    renders: str = ""  # the absolute renders folder it was read from (id clashes across folders)

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.data.values()) + (0 if self.labels is None else self.labels.nbytes)


def source_digest(sources: dict[str, str]) -> str:
    """One sha256 over the sorted (path, sha256) list: changes when any source file changes."""
    h = hashlib.sha256()
    for k in sorted(sources):
        h.update(f"{k}\0{sources[k]}\n".encode())
    return h.hexdigest()


def _decode_png(buf: bytes, where: str) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ScanInvalid(f"{where}: unreadable PNG")
    # Same channel order as hcdata.format.read_png (RGB in memory).
    return img[..., ::-1] if img.ndim == 3 else img


def _read_bytes(path: Path, where: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise ScanInvalid(f"{where}: missing") from None
    except OSError as e:
        raise ScanInvalid(f"{where}: unreadable ({e})") from None


def _scan_plan(scan_dir: Path, passes: Iterable[str] | None, labels: str = "default"):
    """Validate meta.json; return (meta, bytes, passes, views, labelled views, label folder,
    label source)."""
    try:
        meta = fmt.read_meta(scan_dir)
    except fmt.FormatError as e:
        raise ScanInvalid(f"meta.json: {e}") from None
    meta_bytes = _read_bytes(scan_dir / fmt.META_FILE, "meta.json")
    try:
        if meta["scan_id"] != scan_dir.name:
            raise ScanInvalid(f"meta.json: scan_id {meta['scan_id']!r} != folder name {scan_dir.name!r}")
        have = list(meta["passes"])
        cams = meta["cameras"]
        views = [c["name"] for c in cams]
    except (KeyError, TypeError) as e:
        raise ScanInvalid(f"meta.json: missing or malformed field {e}") from None
    from hcdata.renders import check_names

    try:  # view names become paths (<pass>/<view>.png): the one safe-name rule
        check_names(meta, "meta.json")
    except fmt.FormatError as e:
        raise ScanInvalid(str(e)) from None
    unknown = [p for p in have if p not in fmt.PASSES]
    if unknown:
        raise ScanInvalid(f"meta.json: unknown passes {unknown}")
    want = have if passes is None else list(passes)
    missing = [p for p in want if p not in have]
    if missing:
        raise ScanInvalid(f"passes {missing} not rendered (have {have})")
    if not views or len(set(views)) != len(views):
        raise ScanInvalid("meta.json: no cameras, or duplicate view names")
    for d in (fmt.LABELS_DIR, fmt.FUSED_LABELS_DIR):  # never packed as "no labels" by mistake
        why = fmt.folder_problem(scan_dir / d)
        if why:
            raise ScanInvalid(why)
    ldir, source = resolve_labels(scan_dir, views, labels)
    labelled = [v for v in views if (scan_dir / ldir / f"{v}.png").is_file()]
    if labelled:
        from hcdata.edits import stale_fused, stale_labels

        why = stale_labels(scan_dir)  # label maps that lack an acknowledged labeller edit
        if not why and ldir == fmt.FUSED_LABELS_DIR:
            why = stale_fused(scan_dir)  # fused from label maps that changed since
        if why:
            raise ScanInvalid(why)
    return meta, meta_bytes, want, views, labelled, ldir, (source if labelled else None)


LABEL_CHOICES = ("default", "fused", "manual", "auto")


def _has_maps(d: Path, views: list[str]) -> bool:
    return any((d / f"{v}.png").is_file() for v in views)


def recorded_label_source(scan_dir: Path) -> str | None:
    """What annotation/record.json says labels/ holds: its "label_source", else "auto" for a
    record of ``annotate --auto`` and "manual" for any other; None without a record."""
    p = scan_dir / "annotation" / "record.json"
    if not p.is_file():
        return None
    try:
        rec = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ScanInvalid(f"annotation/record.json: unreadable ({e})") from None
    if not isinstance(rec, dict):
        raise ScanInvalid("annotation/record.json: not a JSON object")
    src = rec.get("label_source")
    if src in ("manual", "auto"):
        return src
    return "auto" if str(rec.get("mode", "")).startswith("auto") else "manual"


def resolve_labels(scan_dir: Path, views: list[str], choice: str = "default") -> tuple[str, str]:
    """(label folder, label source) for ``hcdata pack --labels``: fused = labels_fused/;
    manual / auto = labels/ when annotation/record.json says so; default = fused when
    present, else labels/ whatever it holds."""
    if choice not in LABEL_CHOICES:
        raise ValueError(f"--labels {choice!r}: expected one of {', '.join(LABEL_CHOICES)}")
    publish.recover(scan_dir, fmt.FUSED_LABELS_DIR)  # a fusion killed mid-swap (hcdata.publish)
    if choice == "fused" or (choice == "default" and _has_maps(scan_dir / fmt.FUSED_LABELS_DIR, views)):
        if not _has_maps(scan_dir / fmt.FUSED_LABELS_DIR, views):
            raise ScanInvalid(f"{fmt.FUSED_LABELS_DIR}/: no fused labels (run hcdata labels fuse)")
        # the label-set contract: a fused set has one map per camera, or it is not packed
        missing = [v for v in views if not (scan_dir / fmt.FUSED_LABELS_DIR / f"{v}.png").is_file()]
        if missing:
            raise ScanInvalid(f"{fmt.FUSED_LABELS_DIR}/: incomplete label set: {len(missing)} of {len(views)} "
                              f"views have no map ({', '.join(missing[:3])}{', ...' if len(missing) > 3 else ''}); "
                              "run hcdata labels fuse again")
        return fmt.FUSED_LABELS_DIR, "fused"
    if choice == "default":
        try:
            return fmt.LABELS_DIR, recorded_label_source(scan_dir) or "labels"
        except ScanInvalid:
            return fmt.LABELS_DIR, "labels"  # the source is only recorded; a bad record does not block
    src = recorded_label_source(scan_dir)
    if src != choice:
        raise ScanInvalid(f"annotation/record.json: labels/ are {src or 'of unknown source (no record)'}, "
                          f"not {choice}")
    return fmt.LABELS_DIR, src


def scan_sources(scan_dir: Path, passes: Iterable[str] | None = None, labels: str = "default") -> dict[str, str]:
    """sha256 of the files a pack of this scan reads (for change detection), without decoding."""
    scan_dir = Path(scan_dir)
    _, meta_bytes, want, views, labelled, ldir, _ = _scan_plan(scan_dir, passes, labels)
    rels = [f"{p}/{v}.png" for p in want for v in views] + [f"{ldir}/{v}.png" for v in labelled]
    if (scan_dir / fmt.BODY_FILE).is_file():
        rels.append(fmt.BODY_FILE)
    out = {fmt.META_FILE: hashlib.sha256(meta_bytes).hexdigest()}
    for r in rels:
        out[r] = sha256_file(scan_dir / r) if (scan_dir / r).is_file() else "missing"
    return out


def load_scan_for_pack(scan_dir: Path, passes: Iterable[str] | None = None, labels: str = "default") -> LoadedScan:
    """Read and validate a whole scan into memory; raises ScanInvalid (never a partial result).
    ``labels``: which label set to pack (:func:`resolve_labels`)."""
    scan_dir = Path(scan_dir)
    meta, meta_bytes, want, views, labelled, ldir, label_source = _scan_plan(scan_dir, passes, labels)
    cams = meta["cameras"]
    try:
        sizes = {(int(c["height"]), int(c["width"])) for c in cams}
        K = np.array([c["K"] for c in cams], np.float64)
        w2c = np.array([c["w2c"] for c in cams], np.float64)
        tiers = [str(c["tier"]) for c in cams]
        center = np.asarray(meta["normalization"]["center"], np.float64)
        scale = float(meta["normalization"]["scale"])
    except (KeyError, TypeError, ValueError) as e:
        raise ScanInvalid(f"meta.json: malformed cameras/normalization ({e})") from None
    if len(sizes) != 1:
        raise ScanInvalid(f"meta.json: views of different sizes {sorted(sizes)}")
    (H, W), = sizes
    if K.shape != (len(cams), 3, 3) or w2c.shape != (len(cams), 4, 4):
        raise ScanInvalid("meta.json: K must be 3x3 and w2c 4x4")
    if not (np.isfinite(K).all() and np.isfinite(w2c).all()):
        raise ScanInvalid("meta.json: non-finite camera values")
    bad = [v for v, T in zip(views, w2c) if not is_rotation(T[:3, :3]) or not np.allclose(T[3], [0, 0, 0, 1])]
    if bad:
        raise ScanInvalid(f"meta.json: w2c is not a rigid transform for views {bad[:3]}")
    if center.shape != (3,) or not np.isfinite(center).all() or not (np.isfinite(scale) and scale > 0):
        raise ScanInvalid("meta.json: bad normalization")

    sources = {fmt.META_FILE: hashlib.sha256(meta_bytes).hexdigest()}
    data = {}
    for p in want:
        spec = fmt.PASSES[p]
        shape = (H, W) if spec.channels == 1 else (H, W, spec.channels)
        arr = np.empty((len(views),) + shape, spec.dtype)
        for i, v in enumerate(views):
            rel = f"{p}/{v}.png"
            buf = _read_bytes(scan_dir / rel, rel)
            sources[rel] = hashlib.sha256(buf).hexdigest()
            img = _decode_png(buf, rel)
            if img.shape != shape or img.dtype != np.dtype(spec.dtype):
                raise ScanInvalid(f"{rel}: {img.dtype}{list(img.shape)}, expected {spec.dtype}{list(shape)}")
            arr[i] = img
        data[p] = arr
    labels = None
    if labelled:
        labels = np.empty((len(labelled), H, W), np.uint8)
        for k, v in enumerate(labelled):
            rel = f"{ldir}/{v}.png"
            buf = _read_bytes(scan_dir / rel, rel)
            sources[rel] = hashlib.sha256(buf).hexdigest()
            img = _decode_png(buf, rel)
            if img.shape != (H, W) or img.dtype != np.uint8:
                raise ScanInvalid(f"{rel}: {img.dtype}{list(img.shape)}, expected uint8[{H}, {W}]")
            if ((img >= NUM_CLASSES) & (img != IGNORE)).any():
                raise ScanInvalid(f"{rel}: label ids outside 0..{NUM_CLASSES - 1} and {IGNORE}")
            labels[k] = img
    body = None
    if (scan_dir / fmt.BODY_FILE).is_file():
        buf = _read_bytes(scan_dir / fmt.BODY_FILE, fmt.BODY_FILE)
        sources[fmt.BODY_FILE] = hashlib.sha256(buf).hexdigest()
        try:
            import io

            with np.load(io.BytesIO(buf), allow_pickle=False) as z:
                body = {k: z[k] for k in z.files}
        except Exception as e:  # a corrupt npz raises many kinds of errors
            raise ScanInvalid(f"{fmt.BODY_FILE}: unreadable ({e})") from None
    return LoadedScan(scan_id=scan_dir.name, meta=meta, meta_bytes=meta_bytes, passes=want, views=views,
                      tiers=tiers, height=H, width=W, K=K, w2c=w2c, data=data, labelled=labelled,
                      labels=labels, body=body, sources=sources, label_source=label_source,
                      renders=str(scan_dir.resolve().parent))
