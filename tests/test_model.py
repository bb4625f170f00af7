"""HumanCrafter network: config I/O, ablation switches, geometry, attention equivalences."""
import math

import pytest
import torch
import yaml

from hcmodel.cameras import intrinsics, look_at_w2c, pixel_rays, plucker_embedding, project_points, unproject_depth
from hcmodel.config import Config, config_to_dict, load_config, save_config, tiny_config
from hcmodel.layers import Block, GroupedQueryAttention, RelativePositionBias
from hcmodel.network import HumanCrafter, count_parameters

H = W = 16


def cameras(B, V, dtype=torch.float32):
    K = intrinsics(22.0, W, H, dtype).expand(B, V, 3, 3).clone()
    w2c = torch.stack([look_at_w2c((2.8 * math.sin(a), 0.2, -2.8 * math.cos(a)), dtype=dtype)
                       for a in torch.linspace(0, math.pi, V + 1)[:-1].tolist()])
    return K, w2c.expand(B, V, 4, 4).clone()


# ---------------------------------------------------------------------------------------- config
def test_config_defaults_match_paper():
    c = Config()
    assert (c.model.scale_min, c.model.scale_max, c.model.sh_degree) == (5e-4, 2e-2, 3)
    assert (c.model.dino_dim, c.model.num_classes, c.model.min_opacity) == (384, 28, 0.005)
    assert (c.loss.mse, c.loss.mask, c.loss.lpips, c.loss.dist) == (1.0, 1.0, 0.1, 0.5)
    assert c.train.betas == (0.9, 0.95) and c.train.weight_decay == 0.05 and c.train.lr == 4e-4
    assert c.train.warmup_steps == 2000 and c.train.grad_clip == 1.0 and c.train.precision == "bf16"
    assert [(s.iters, s.resolution) for s in c.train.stages] == [(80000, 256), (20000, 512)]


def test_config_yaml_roundtrip_and_overrides(tmp_path):
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump({"preset": "tiny", "model": {"n_blocks": 3, "body_prior": "depth"},
                                    "loss": {"dist": 0.0}}))
    cfg = load_config(path, ["model.n_blocks=2", "model.camera_embedding=false",
                             "train.stages.0.iters=9", "model.dino_weights=/x/y.pth"])
    assert cfg.model.n_blocks == 2 and cfg.model.body_prior == "depth" and cfg.loss.dist == 0.0
    assert cfg.model.d_model == 32 and cfg.model.camera_embedding is False  # preset + override
    assert cfg.train.stages[0].iters == 9 and cfg.model.dino_weights == "/x/y.pth"
    save_config(cfg, tmp_path / "out.yaml")
    assert load_config(tmp_path / "out.yaml") == cfg
    assert config_to_dict(load_config(None, [])) == config_to_dict(Config())


@pytest.mark.parametrize("bad, err", [(["model.n_blockz=2"], KeyError), (["modl.n_blocks=2"], KeyError),
                                      (["model.n_blocks=two"], TypeError),
                                      (["model.body_prior=mesh"], ValueError), (["preset=huge"], KeyError)])
def test_config_rejects_bad_overrides(bad, err):
    with pytest.raises(err):
        load_config(None, bad)


# ---------------------------------------------------------------------------------------- geometry
def test_yaml_exponent_floats_are_numbers(tmp_path):
    path = tmp_path / "cfg.yaml"
    path.write_text("train:\n  lr: 1e-4\n")  # YAML 1.1 reads this as the string "1e-4"
    assert load_config(path, ["loss.mask=2e-1"]).train.lr == 1e-4
    assert load_config(path, ["loss.mask=2e-1"]).loss.mask == 0.2


def test_initial_gaussians_start_semi_transparent_with_identity_rotation():
    """The decoder bias is laid out for pixel_shuffle: every pixel of a patch starts at
    opacity sigmoid(-2) and quaternion (1, 0, 0, 0)."""
    cfg = tiny_config(["model.dino_random_init=true", "model.body_prior=none"])
    model = HumanCrafter(cfg)
    K, w2c = cameras(1, 1)
    with torch.no_grad():
        out = model(torch.rand(1, 1, 3, H, W), K, w2c, None)
    g = out.gaussians
    assert torch.allclose(g.opacities, torch.sigmoid(torch.tensor(-2.0)), atol=0.03)
    assert (g.quats[..., 0] > 0.95).all()


def test_unprojection_roundtrip():
    g = torch.Generator().manual_seed(0)
    K = torch.tensor([[30.0, 0, 7.3], [0, 28.0, 9.1], [0, 0, 1]], dtype=torch.float64)
    w2c = look_at_w2c((1.0, 0.7, -2.5), target=(0.1, 0.2, 0.0), dtype=torch.float64)
    depth = 1.0 + torch.rand(H, W, generator=g, dtype=torch.float64) * 3
    pts = unproject_depth(depth, K, w2c)
    uv, z = project_points(pts.reshape(-1, 3), K, w2c)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                            indexing="ij")
    torch.testing.assert_close(uv, torch.stack([xs, ys], -1).reshape(-1, 2) + 0.5)
    torch.testing.assert_close(z, depth.reshape(-1))
    # the world points lie on the pixel rays, at distance z / cos(angle to the optical axis)
    origins, dirs = pixel_rays(K, w2c, H, W)
    fwd = w2c[2, :3]
    t = ((pts - origins) * dirs).sum(-1)
    torch.testing.assert_close(origins + t[..., None] * dirs, pts)
    torch.testing.assert_close(t * (dirs @ fwd), depth)


def test_plucker_embedding():
    K, w2c = cameras(1, 2)
    pl = plucker_embedding(K, w2c, H, W)
    assert pl.shape == (1, 2, 6, H, W)
    moment, d = pl[:, :, :3], pl[:, :, 3:]
    torch.testing.assert_close(d.norm(dim=2), torch.ones(1, 2, H, W))
    torch.testing.assert_close((moment * d).sum(2), torch.zeros(1, 2, H, W), atol=1e-5, rtol=0)


# ---------------------------------------------------------------------------------------- network
ABLATIONS = {
    "full": [],
    "no_prior": ["model.body_prior=none"],
    "prior_depth": ["model.body_prior=depth"],
    "prior_coords": ["model.body_prior=coords"],
    "no_camera_embedding": ["model.camera_embedding=false"],
    "no_dino": ["model.use_dino=false"],
    "no_pixel_align": ["model.pixel_align=false"],
    "no_dino_no_pa": ["model.use_dino=false", "model.pixel_align=false"],
    "pa_only_decoder": ["model.decode_tokens=false"],
    "no_rel_bias": ["model.rel_pos_bias=false"],
    "sh0_mha": ["model.sh_degree=0", "model.n_kv_heads=4"],
}


# every switch with k_v = 1, and k_v = 2 on two variants (kept small for the 2-core CI)
CASES = [(name, 1) for name in ABLATIONS] + [("full", 2), ("no_pixel_align", 2)]


@pytest.mark.parametrize("name, views", CASES)
def test_forward_backward_shapes(name, views):
    torch.manual_seed(0)
    cfg = tiny_config(ABLATIONS[name])
    model = HumanCrafter(cfg)
    B = 2
    K, w2c = cameras(B, views)
    prior = torch.randn(B, views, cfg.model.prior_channels, H, W) if cfg.model.prior_channels else None
    out = model(torch.rand(B, views, 3, H, W), K, w2c, prior)
    g = out.gaussians
    N = views * H * W
    nsh = (cfg.model.sh_degree + 1) ** 2
    assert g.means.shape == (B, N, 3) and g.quats.shape == (B, N, 4) and g.scales.shape == (B, N, 3)
    assert g.opacities.shape == (B, N) and g.sh.shape == (B, N, nsh, 3)
    assert g.features.shape == (B, N, cfg.model.feature_dim) and out.depth.shape == (B, views, 1, H, W)
    torch.testing.assert_close(g.quats.norm(dim=-1), torch.ones(B, N))
    assert g.scales.min() >= 5e-4 and g.scales.max() <= 2e-2
    assert 0 <= g.opacities.min() and g.opacities.max() <= 1
    # means = unprojected depth + offset
    base = unproject_depth(out.depth[:, :, 0], K, w2c).reshape(B, N, 3)
    torch.testing.assert_close(g.means - base, out.offset.permute(0, 1, 3, 4, 2).reshape(B, N, 3))
    Kn, w2cn = cameras(B, 3)
    r = g.render(Kn, w2cn, W, H, background=1.0)
    head = model.semantic_head(r["features"])
    assert r["rgb"].shape == (B, 3, 3, H, W) and head["logits"].shape == (B, 3, 28, H, W)
    assert head["dino"].shape == (B, 3, 384, H, W)
    loss = r["rgb"].mean() + r["alpha"].mean() + head["logits"].logsumexp(2).mean() + head["dino"].mean()
    loss.backward()
    # every parameter is used (decode_tokens=false builds no last-block token update): DDP
    # needs no unused-parameter scan
    no_grad = {n for n, p in model.named_parameters() if p.requires_grad and p.grad is None}
    assert not no_grad, f"parameters without gradient: {sorted(no_grad)}"
    grads = [p.grad for p in model.trainable_parameters() if p.grad is not None]
    assert model.dino is None or all(p.grad is None for p in model.dino.parameters())
    assert sum(float(gr.abs().sum()) for gr in grads) > 0


def test_missing_body_prior_is_an_error():
    model = HumanCrafter(tiny_config())
    K, w2c = cameras(1, 1)
    with pytest.raises(ValueError, match="body_prior"):
        model(torch.rand(1, 1, 3, H, W), K, w2c)


def test_gradient_checkpointing_is_exact():
    torch.manual_seed(0)
    a = HumanCrafter(tiny_config())
    b = HumanCrafter(tiny_config(["model.grad_checkpointing=true"]))
    b.load_state_dict(a.state_dict())
    K, w2c = cameras(1, 2)
    x, prior = torch.rand(1, 2, 3, H, W), torch.randn(1, 2, 3, H, W)
    outs = []
    for m in (a, b):
        g = m(x, K, w2c, prior).gaussians
        (g.means.sum() + g.sh.sum() + g.features.sum()).backward()
        outs.append((g.means.detach(), [p.grad for p in m.trainable_parameters() if p.grad is not None]))
    torch.testing.assert_close(outs[0][0], outs[1][0])
    assert len(outs[0][1]) == len(outs[1][1]) > 10
    for ga, gb in zip(outs[0][1], outs[1][1]):
        torch.testing.assert_close(ga, gb)


def test_state_dict_excludes_frozen_dino_and_reloads():
    a = HumanCrafter(tiny_config())
    sd = a.state_dict()
    assert not any(k.startswith("dino.") for k in sd)
    assert sum(v.numel() for v in sd.values()) == count_parameters(a)["trainable"]
    b = HumanCrafter(tiny_config(["model.dino_random_init=true"]))
    b.load_state_dict(sd)
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert ka == kb and torch.equal(va, vb)
    a.train()
    assert a.training and not a.dino.training


def test_default_config_builds_with_expected_size():
    model = HumanCrafter(load_config(None, ["model.dino_random_init=true"]))
    n = count_parameters(model)
    assert n["frozen"] == 22_058_112  # ViT-S/14 with 4 registers
    assert 30e6 < n["trainable"] < 50e6  # the paper reports ~42M


# ---------------------------------------------------------------------------------------- attention
def test_gqa_equals_standard_mha_when_kv_heads_equal_heads():
    torch.manual_seed(0)
    dim, heads = 32, 4
    ours = GroupedQueryAttention(dim, heads, heads)
    ref = torch.nn.MultiheadAttention(dim, heads, bias=False, batch_first=True)
    with torch.no_grad():
        k_w, v_w = ours.kv.weight.view(2, dim, dim)
        ref.in_proj_weight.copy_(torch.cat([ours.q.weight, k_w, v_w]))
        ref.out_proj.weight.copy_(ours.out.weight)
    x = torch.randn(2, 10, dim)
    mask = torch.randn(heads, 10, 10)
    got, _ = ours(x, mask[None])
    want, _ = ref(x, x, x, attn_mask=mask.repeat(2, 1, 1), need_weights=False)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_gqa_shares_kv_across_query_groups():
    torch.manual_seed(0)
    att = GroupedQueryAttention(32, 4, 2)
    x = torch.randn(1, 6, 32)
    q, k, v = att.qk(x)
    torch.testing.assert_close(k[:, 0], k[:, 1])
    torch.testing.assert_close(k[:, 2], k[:, 3])
    assert not torch.allclose(k[:, 1], k[:, 2])


def test_pixel_align_aggregation_equals_explicit_softmax():
    torch.manual_seed(0)
    dim, heads, kv, d2, V, rows, cols = 32, 4, 2, 24, 2, 3, 2
    block = Block(dim, heads, kv, 2.0)
    rel = RelativePositionBias(heads, ref_grid=4)
    with torch.no_grad():
        rel.table.normal_()
        rel.view_bias.normal_()
    N = V * rows * cols
    x, f = torch.randn(2, N, dim), torch.randn(2, N, d2)
    bias = rel(V, rows, cols)
    _, f_out = block(x, bias, f)
    q, k, _ = block.attn.qk(block.norm1(x))
    weights = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(dim // heads) + bias.dense(), dim=-1)
    f_heads = f.view(2, N, heads, d2 // heads).transpose(1, 2)
    agg = (weights @ f_heads).transpose(1, 2).reshape(2, N, d2)
    torch.testing.assert_close(f_out, 0.5 * (f + agg), atol=1e-5, rtol=1e-5)
    # and the token stream is unaffected by the feature stream
    x_with, _ = block(x, bias, f)
    x_without, _ = block(x, bias, None)
    torch.testing.assert_close(x_with, x_without)


def test_relative_position_bias_layout():
    rel = RelativePositionBias(2, ref_grid=3)
    with torch.no_grad():
        rel.table.copy_(torch.arange(2 * 25, dtype=torch.float32).view(2, 5, 5))
        rel.view_bias.copy_(torch.tensor([[0.0, 100.0], [0.0, 100.0]]))
    b = rel(2, 3, 3).dense()                           # [2, 18, 18]
    # token 0 = (view 0, row 0, col 0); token 5 = (view 0, row 1, col 2): dy = -1, dx = -2
    assert b[0, 0, 5] == rel.table[0, -1 + 2, -2 + 2] + 100
    assert b[0, 0, 9 + 5] == rel.table[0, 1, 0]        # same offset, other view
    # other grid sizes reuse the table through resizing (same centre value = zero offset)
    b2 = rel(1, 5, 5).dense()
    assert b2.shape == (2, 25, 25) and torch.allclose(b2[0, 0, 0], rel.table[0, 2, 2] + 100)
