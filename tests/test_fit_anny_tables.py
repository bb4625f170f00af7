"""The Anny part/region tables (tools/make_part_tables.py --anny, from Anny's skinning bones):
checked without building Anny (that takes minutes and caches outside the repository)."""
from __future__ import annotations

import numpy as np

from hcdata.body import BODY_CLASSES, REGION, part_table, region_table
from hcdata.body.anny import N_VERTICES, bone_part
from hcdata.body.body import TOPOLOGY
from hcdata.classes import CLASS_ID, CLASS_NAMES


def test_anny_topology_registered_and_tables_complete():
    assert TOPOLOGY[N_VERTICES] == "anny"
    parts, regions = part_table("anny"), region_table("anny")
    assert len(parts) == len(regions) == N_VERTICES
    assert set(BODY_CLASSES) <= set(np.unique(parts).tolist())
    for name in ("head", "neck", "chest", "pelvis"):
        assert (regions == REGION[name]).sum() > 50, name


def test_anny_tables_left_right_balanced():
    parts = part_table("anny")
    for name in CLASS_NAMES:
        if name.startswith("Left_") and (parts == CLASS_ID[name]).any():
            right = CLASS_ID[name.replace("Left_", "Right_")]
            assert (parts == CLASS_ID[name]).sum() == (parts == right).sum(), name  # Anny is symmetric


def test_bone_rules():
    assert CLASS_NAMES[bone_part("upperleg02.L")] == "Left_Upper_Leg"
    assert CLASS_NAMES[bone_part("lowerarm01.R")] == "Right_Lower_Arm"
    assert CLASS_NAMES[bone_part("toe3-2.R")] == "Right_Foot"
    assert CLASS_NAMES[bone_part("finger2-1.L")] == "Left_Hand"
    assert CLASS_NAMES[bone_part("clavicle.L")] == "Torso"
    assert CLASS_NAMES[bone_part("neck02")] == "Face_Neck"
    assert CLASS_NAMES[bone_part("spine03")] == "Torso"
