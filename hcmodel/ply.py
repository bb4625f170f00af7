"""Semantic Gaussians <-> binary PLY in the standard 3DGS layout plus extra properties.

Vertex properties, in order (float32 unless noted), as the 3DGS reference writes them:
  x y z, nx ny nz (zeros), f_dc_0..2, f_rest_0..(3(K-1)-1) (channel-major: all R coefficients,
  then G, then B), opacity (logit), scale_0..2 (log), rot_0..3 (unit quaternion w, x, y, z),
then the extras: class_id (uchar, argmax of the semantic head on the Gaussian's feature) and
feat_0..F-1 (the semantic feature vector). Viewers that know 3DGS ignore unknown properties.
SH follow 3DGS (colour = 0.5 + SH·Y, f_dc = (rgb - 0.5) / C0). World frame: +Y up, the
normalized scan frame of the training data.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch


def gaussian_arrays(means, quats, scales, opacities, sh, features, class_id) -> dict[str, np.ndarray]:
    """Per-property numpy columns for N Gaussians (tensors without the batch dim)."""
    N = means.shape[0]
    sh = sh.detach().float().cpu()
    o = opacities.detach().float().cpu().clamp(1e-6, 1 - 1e-6)
    cols: dict[str, np.ndarray] = {}
    xyz = means.detach().float().cpu().numpy()
    for i, a in enumerate("xyz"):
        cols[a] = xyz[:, i]
    for a in ("nx", "ny", "nz"):
        cols[a] = np.zeros(N, np.float32)
    dc = sh[:, 0, :].numpy()
    for i in range(3):
        cols[f"f_dc_{i}"] = dc[:, i]
    rest = sh[:, 1:, :].transpose(1, 2).reshape(N, -1).numpy()
    for i in range(rest.shape[1]):
        cols[f"f_rest_{i}"] = rest[:, i]
    cols["opacity"] = torch.log(o / (1 - o)).numpy()
    ls = torch.log(scales.detach().float().cpu().clamp_min(1e-12)).numpy()
    for i in range(3):
        cols[f"scale_{i}"] = ls[:, i]
    q = torch.nn.functional.normalize(quats.detach().float().cpu(), dim=-1).numpy()
    for i in range(4):
        cols[f"rot_{i}"] = q[:, i]
    cols["class_id"] = class_id.detach().cpu().numpy().astype(np.uint8)
    f = features.detach().float().cpu().numpy()
    for i in range(f.shape[1]):
        cols[f"feat_{i}"] = f[:, i]
    return cols


def write_ply(path: str | os.PathLike, cols: dict[str, np.ndarray]) -> Path:
    """Binary little-endian PLY, one vertex element with ``cols`` as properties (atomic write)."""
    path = Path(path)
    names = list(cols)
    n = len(cols[names[0]])
    dtype = [(k, "u1" if cols[k].dtype == np.uint8 else "<f4") for k in names]
    arr = np.empty(n, dtype=dtype)
    for k in names:
        arr[k] = cols[k]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property {'uchar' if t == 'u1' else 'float'} {k}" for k, t in dtype]
    header.append("end_header")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(arr.tobytes())
    os.replace(tmp, path)
    return path


def read_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Columns of a binary little-endian vertex-only PLY (what :func:`write_ply` writes)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: only binary little-endian PLY is supported")
    n = next(int(h.split()[2]) for h in header if h.startswith("element vertex"))
    types = {"float": "<f4", "uchar": "u1", "int": "<i4", "double": "<f8", "uint": "<u4"}
    dtype = [(h.split()[2], types[h.split()[1]]) for h in header if h.startswith("property")]
    arr = np.frombuffer(data, dtype=dtype, count=n, offset=end)
    return {k: arr[k].copy() for k, _ in dtype}
