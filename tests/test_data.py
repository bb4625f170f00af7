"""hcmodel.data: resizing + K scaling, view plans, resumable/distributed sampler, samples from shards."""
import numpy as np
import pytest
import torch

from hcmodel.cameras import project_points, unproject_depth
from hcmodel.config import tiny_config
from hcmodel.data import (ResumableSampler, ShardViews, choose_inputs, choose_targets, collate,
                          make_loader, resize_images, resize_nearest, scale_intrinsics)


@pytest.fixture(scope="session")
def shards(tmp_path_factory):
    from hcmodel.data import sample_shards
    return sample_shards(tmp_path_factory.getbasetemp() / "hcmodel_samples", n_scans=6, size=64)


def cfg(*extra):
    return tiny_config(["data.resolution=32", "data.num_workers=0", *extra])


def test_resize_rules_and_scaled_K_reproject():
    x = torch.arange(16.0).reshape(1, 1, 4, 4)
    assert resize_images(x, 2)[0, 0].tolist() == [[2.5, 4.5], [10.5, 12.5]]   # 2x2 block means
    lab = torch.tensor([[[0, 1, 2, 3], [4, 5, 6, 7], [8, 9, 10, 11], [12, 13, 14, 15]]], dtype=torch.uint8)
    small = resize_nearest(lab, 2)
    assert small.dtype == torch.uint8
    # centre-aligned nearest: output pixel i samples the input pixel whose centre is nearest to
    # its own centre, (i + 0.5) * s - 0.5 (rounded half up: torch's nearest-exact); 'nearest'
    # (floor(i * s), a half-pixel shift) picks [[0, 2], [8, 10]]
    assert small[0].tolist() == [[5, 7], [13, 15]]
    big = torch.arange(36, dtype=torch.uint8).reshape(1, 6, 6)
    src = np.floor((np.arange(4) + 0.5) * 6 / 4 - 0.5 + 0.5).astype(int)   # [0, 2, 3, 5]
    assert resize_nearest(big, 4)[0].tolist() == big[0][src][:, src].tolist()
    depth = torch.arange(36.0).reshape(1, 6, 6)
    assert resize_nearest(depth, 4)[0].tolist() == depth[0][src][:, src].tolist()
    # a point projecting to pixel centre (ix + .5) at 64 px lands at the matching spot at 32 px
    K = torch.tensor([[80.0, 0, 32], [0, 80.0, 32], [0, 0, 1]])
    w2c = torch.eye(4)
    w2c[2, 3] = 3.0
    K2 = scale_intrinsics(K, (64, 64), (32, 32))
    depth = torch.full((64, 64), 2.0)
    pts = unproject_depth(depth, K, w2c)                    # world points of 64-px pixel centres
    uv, _ = project_points(pts.reshape(-1, 3), K2, w2c)
    ys, xs = torch.meshgrid(torch.arange(64.0), torch.arange(64.0), indexing="ij")
    expect = (torch.stack([xs, ys], -1).reshape(-1, 2) + 0.5) / 2  # pixel edges scale linearly
    torch.testing.assert_close(uv, expect, atol=1e-4, rtol=0)


def test_view_plans_follow_policy():
    tiers = ["full"] * 12 + ["upper"] * 12 + ["face"] * 12
    c = cfg("data.k_v=2", "data.input_policy=spread", "data.num_targets=5", "data.num_label_views=3")
    rng = np.random.default_rng(0)
    for _ in range(20):
        ins = choose_inputs(rng, tiers, c)
        assert all(tiers[i] == "full" for i in ins) and (ins[1] - ins[0]) % 12 == 6  # opposite
        tg, use = choose_targets(rng, tiers, ins, [0, 3, 6, 20], c)
        assert len(tg) == 8 and not set(tg) & set(ins)
        k = min(3, len([i for i in [0, 3, 6, 20] if i not in ins]))
        assert use == [False] * 5 + [True] * k + [False] * (3 - k)
        assert all(t in (0, 3, 6, 20) for t, u in zip(tg, use) if u)
    # no labels at all: the label slots become ordinary novel views
    tg, use = choose_targets(rng, tiers, [0], [], c)
    assert len(tg) == 8 and not any(use)


def test_sampler_resume_and_ranks():
    ds = list(range(7))
    full = ResumableSampler(ds, seed=3)
    it = iter(full)
    stream = [next(it) for _ in range(30)]
    assert sorted(i for i, e in stream[:7]) == list(range(7)) and {e for _, e in stream[:7]} == {0}
    late = iter(ResumableSampler(ds, seed=3, start=11))
    assert [next(late) for _ in range(19)] == stream[11:]
    # two ranks: disjoint halves of each (padded) epoch, together the whole epoch
    r0, r1 = iter(ResumableSampler(ds, 2, 0, seed=3)), iter(ResumableSampler(ds, 2, 1, seed=3))
    a, b = [next(r0)[0] for _ in range(4)], [next(r1)[0] for _ in range(4)]
    assert set(a) | set(b) == set(range(7)) and len(a) == len(b) == 4


def test_samples_from_shards(shards):
    c = cfg("data.num_targets=2", "data.num_label_views=2")
    ds = ShardViews(shards, "train", c, 32)
    s = ds[(1, 4)]
    assert s["images"].shape == (1, 3, 32, 32) and s["body_prior"].shape == (1, 3, 32, 32)
    assert s["target_images"].shape == (4, 3, 32, 32) and s["target_alpha"].shape == (4, 1, 32, 32)
    assert s["target_labels"].shape == (4, 32, 32) and s["target_labels"].dtype == torch.long
    assert 0 <= s["images"].min() and s["images"].max() <= 1
    # K scaled to 32 px: the principal point sits at the image centre (rig K: cx = W/2)
    torch.testing.assert_close(s["K"][0, :2, 2], torch.tensor([16.0, 16.0]))
    # label slots carry real labels (background 0 + body parts), others are all ignore
    lab = s["target_labels"]
    assert (lab[:2] == 255).all() and ((lab[2:] != 255).float().mean() > 0.5)
    assert set(lab[2:].unique().tolist()) - {255} >= {0}
    # camera-space body normals: unit length on the body, 0 elsewhere
    n = s["body_prior"][0].norm(dim=0)
    assert ((n > 0.5) & (n < 1.05)).float().mean() > 0.05 and (n < 1.05).all()
    # the same key gives the same views; another epoch others
    assert torch.equal(ds[(1, 4)]["target_views"], s["target_views"])
    assert any(not torch.equal(ds[(1, e)]["target_views"], s["target_views"]) for e in range(5, 9))


def test_labels_line_up_with_images(shards):
    """Each label slot holds the labels of the very view its image comes from: the auto labels
    are 0 exactly off the scan's alpha, so label != 0 must equal the target's alpha, pixel for
    pixel, and label / image / camera match the shard's own arrays for that view."""
    from hcdata.shards import open_shards
    ss = open_shards(shards)
    c = cfg("data.num_targets=1", "data.num_label_views=3")
    ds = ShardViews(ss, "train", c, 64)  # stored resolution: no resampling in the comparison
    checked = 0
    for key in [(i, e) for i in range(len(ds)) for e in range(2)]:
        s = ds[key]
        sid = ds.scan_ids[key[0]]
        for k, v in enumerate(s["target_views"].tolist()):
            lab = s["target_labels"][k]
            if (lab == 255).all():
                continue
            assert torch.equal(lab, torch.from_numpy(ss.labels(sid, [v])[0]).long())
            alpha = s["target_alpha"][k, 0] > 0.5
            assert torch.equal(lab != 0, alpha), (sid, v)
            stored = ss.read(sid, [v], ["rgb"])["rgb"][0]
            assert torch.equal((s["target_images"][k] * 255).round().to(torch.uint8).permute(1, 2, 0),
                               torch.from_numpy(stored))
            torch.testing.assert_close(s["target_w2c"][k], torch.from_numpy(ss.cameras(sid, [v])["w2c"][0]).float())
            checked += 1
    assert checked >= 8


def test_loader_with_workers_matches_in_process(shards):
    c = cfg("data.num_targets=1", "data.num_label_views=1")
    ds = ShardViews(shards, "train", c, 16)
    keys = [next(it) for it in [iter(ResumableSampler(ds, seed=0))] for _ in range(4)]
    direct = collate([ds[k] for k in keys[:2]])
    loaded = next(iter(make_loader(ds, 2, 1, ResumableSampler(ds, seed=0))))
    for k in ("images", "target_images", "target_labels", "K", "body_prior"):
        assert torch.equal(direct[k], loaded[k]), k


def test_eval_plan_is_fixed(shards):
    c = cfg()
    ev = ShardViews(shards, "val", c, 32, train=False)
    a, b = ev[0], ev[0]
    assert torch.equal(a["target_views"], b["target_views"]) and a["input_views"].tolist() == [0]
    tv = a["target_views"].tolist()
    assert 0 not in tv and {3, 6, 9} <= set(tv)
    assert (a["target_labels"] != 255).any()
