"""Body stage: the body prior (``Body``: a fitted SMPL/SMPL-X body or a pre-fitted body mesh,
with per-vertex part labels), SMPL/SMPL-X model files + LBS (model), the restricted unpickler for
user pickles (safe_pickle), and the scan-to-body distance. Imports the contracts and hcdata.scans.
docs/body.md has the rules."""
from .body import (AIM_JOINTS, BODY_CLASSES, MISALIGNED_MEDIAN, MISALIGNED_P95, REGION, TOPOLOGY, Body,
                   BodyError, aim_joints, body_from_vertices, part_table, region_table, scan_to_body_distance)
from .load import load_body, load_body_mesh, read_obj_vertices_faces

__all__ = ["AIM_JOINTS", "BODY_CLASSES", "MISALIGNED_MEDIAN", "MISALIGNED_P95", "REGION", "TOPOLOGY", "Body",
           "BodyError", "aim_joints", "body_from_vertices", "load_body", "load_body_mesh", "part_table",
           "read_obj_vertices_faces", "region_table", "scan_to_body_distance"]
