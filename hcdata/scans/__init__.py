"""Scans stage: find scans on disk (discover) and load a mesh with its albedo (mesh); the one
input error type (errors). Imports nothing of hcdata but the shared contracts."""
from .discover import MESH_EXTS, PARAM_EXTS, ScanSource, discover_scans
from .errors import ScanError
from .mesh import ScanMesh, load_scan_mesh

__all__ = ["MESH_EXTS", "PARAM_EXTS", "ScanError", "ScanMesh", "ScanSource", "discover_scans",
           "load_scan_mesh"]
