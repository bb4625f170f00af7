"""One camera convention across packages: the model's torch camera maths agrees with the render
stage's (hcdata.geometry) on real renders."""
import numpy as np
import torch

from hcdata import geometry
from hcdata.renders import list_scans, load_scan
from hcmodel import cameras


def test_model_unprojection_matches_renders(rendered):
    scan = load_scan(list_scans(rendered)[0])
    for view in ("full_000", "upper_004", "face_009"):
        cam = scan.camera(view)
        depth = scan.read(view, "depth")
        ref = geometry.unproject_depth(cam.K, cam.w2c, depth.astype(np.float64))
        ours = cameras.unproject_depth(torch.from_numpy(depth).double(), torch.from_numpy(cam.K),
                                       torch.from_numpy(cam.w2c)).numpy()
        fg = depth > 0
        assert np.allclose(ours[fg], ref[fg], atol=1e-9)
        uv, z = cameras.project_points(torch.from_numpy(ref[fg]), torch.from_numpy(cam.K),
                                       torch.from_numpy(cam.w2c))
        iy, ix = np.nonzero(fg)
        assert np.allclose(uv.numpy(), np.stack([ix + 0.5, iy + 0.5], -1), atol=1e-6)
        assert np.allclose(z.numpy(), depth[fg], atol=1e-6)


def test_model_look_at_matches_rig():
    rng = np.random.default_rng(0)
    for _ in range(4):
        eye, target = rng.normal(size=3) * 3, rng.normal(size=3) * 0.2
        a = geometry.look_at(eye, target)
        b = cameras.look_at_w2c(tuple(eye), tuple(target), dtype=torch.float64).numpy()
        assert np.allclose(a, b, atol=1e-12)
