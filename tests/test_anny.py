"""The Anny adapter (hcdata/body/anny.py) on the real model: the project's frame (+Y up, facing
+Z, the subject's left at +X) checked against anatomy rather than against the adapter's own
rotation, and the shipped part tables reproduced from the model's skinning. Builds Anny (about
2 min on 2 cores the first time; anny caches the build under $ANNY_CACHE_DIR)."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("anny", reason="anny is not installed (pip install '.[fit]')")

from hcdata.body import part_table, region_table  # noqa: E402
from hcdata.classes import CLASS_ID  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def anny_rest():
    import torch

    from hcdata.body.anny import AnnyModel

    m = AnnyModel.load()
    with torch.no_grad():
        v, kps = m.forward(torch.zeros(m.n_pose, 3), torch.zeros(m.n_shape))
    return m, v.numpy(), kps.numpy()


def test_frame_is_y_up_facing_z_left_at_plus_x(anny_rest):
    from hcdata.body.anny import N_VERTICES
    from hcdata.fit.keypoints import COCO

    m, v, kps = anny_rest
    assert v.shape == (N_VERTICES, 3) and m.faces.max() < N_VERTICES
    ext = v.max(0) - v.min(0)
    assert np.argmax(ext) == 1 and 1.4 < ext[1] < 2.0, ext  # standing, metres, along +Y
    k = {n: kps[i] for i, n in enumerate(COCO)}
    assert k["nose"][1] > k["left_hip"][1] + 0.5  # head above hips
    assert k["left_ankle"][1] < k["left_knee"][1] < k["left_hip"][1]
    shoulders = (k["left_shoulder"] + k["right_shoulder"]) / 2
    assert k["nose"][2] > shoulders[2] + 0.03  # the nose points forward: facing +Z
    assert k["left_shoulder"][0] > k["right_shoulder"][0] + 0.2  # the subject's left at +X
    parts = part_table("anny")
    assert v[parts == CLASS_ID["Left_Hand"]][:, 0].mean() > 0.3
    assert v[parts == CLASS_ID["Right_Foot"]][:, 0].mean() < 0
    assert v[parts == CLASS_ID["Face_Neck"]][:, 1].mean() > v[parts == CLASS_ID["Torso"]][:, 1].max() - 0.1


def test_shipped_part_tables_reproduce_from_the_skinning(anny_rest):
    from hcdata.body.anny import part_tables

    parts, regions = part_tables(anny_rest[0])
    np.testing.assert_array_equal(parts, part_table("anny"))
    np.testing.assert_array_equal(regions, region_table("anny"))
