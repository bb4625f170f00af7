"""The brush's pixels (annotate.state.compose.stroke_mask) against its definition, computed
independently: pixel centres within the radius of the polyline, the polyline sampled densely."""
from __future__ import annotations

import numpy as np
import pytest

from annotate.state.compose import stroke_mask


def by_sampling(points, radius, shape, n=4000):
    pts = np.asarray(points, np.float64)
    if len(pts) == 1:
        samples = pts
    else:
        t = np.linspace(0, 1, n)[:, None]
        samples = np.concatenate([a + t * (b - a) for a, b in zip(pts[:-1], pts[1:])])
    ys, xs = np.mgrid[: shape[0], : shape[1]]
    centres = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], 1)
    d = np.full(len(centres), np.inf)
    for i in range(0, len(samples), 500):
        diff = centres[:, None, :] - samples[None, i:i + 500, :]
        d = np.minimum(d, np.sqrt((diff ** 2).sum(-1)).min(1))
    return d.reshape(shape), d.reshape(shape) <= radius


@pytest.mark.parametrize("points,radius", [
    ([[10.5, 7.5]], 1.5),                          # a dab on a pixel centre: symmetric
    ([[10.5, 7.5], [25.5, 7.5]], 1.5),             # a horizontal line: 3 rows
    ([[3.2, 4.7], [17.9, 12.1], [30.4, 2.6]], 2.3),  # off-centre, bent
    ([[0.1, 0.1], [39.9, 15.9]], 4.0),             # corner to corner, clipped at the borders
])
def test_stroke_pixels_are_the_centres_within_the_radius(points, radius):
    shape = (16, 40)
    got = stroke_mask({"points": points, "radius": radius}, shape)
    d, want = by_sampling(points, radius, shape)
    clear = np.abs(d - radius) > 0.01  # the dense sampling decides these without doubt
    np.testing.assert_array_equal(got[clear], want[clear])
    assert got.any()


def test_a_dab_is_symmetric_about_its_pixel():
    m = stroke_mask({"points": [[10.5, 7.5]], "radius": 1.5}, (16, 40))
    ys, xs = np.nonzero(m)
    assert (ys.min(), ys.max(), xs.min(), xs.max()) == (6, 8, 9, 11) and m.sum() == 9


@pytest.mark.parametrize("seed", range(8))
def test_random_strokes_at_many_radii(seed):
    rng = np.random.default_rng(seed)
    shape = (48, 64)
    n = int(rng.integers(1, 7))
    points = (rng.random((n, 2)) * [64, 48]).round(2).tolist()
    radius = float(rng.choice([0.5, 1.0, 2.2, 3.7, 7.5, 16.0, 20.0, 33.3]))  # both paths
    got = stroke_mask({"points": points, "radius": radius}, shape)
    d, want = by_sampling(points, radius, shape)
    clear = np.abs(d - radius) > 0.01
    np.testing.assert_array_equal(got[clear], want[clear])
