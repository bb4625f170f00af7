"""DINOv2 ViT-S/14-reg4: official/HF state-dict loading, errors, position-embedding resizing."""
import pytest
import torch

from hcmodel.config import tiny_config
from hcmodel.dinov2 import DinoV2, DinoWeightsMissing, load_dinov2
from hcmodel.network import HumanCrafter


@pytest.fixture(scope="module")
def random_dino():
    return DinoV2().random_init_(seed=7).eval()


def test_official_layout_roundtrip(tmp_path, random_dino):
    sd = random_dino.state_dict()
    for key in ("cls_token", "register_tokens", "pos_embed", "mask_token", "patch_embed.proj.weight",
                "blocks.11.attn.qkv.weight", "blocks.0.ls1.gamma", "blocks.3.mlp.fc2.bias", "norm.weight"):
        assert key in sd
    assert sd["pos_embed"].shape == (1, 1 + 37 * 37, 384)
    assert sd["register_tokens"].shape == (1, 4, 384)
    path = tmp_path / "dinov2_vits14_reg4_pretrain.pth"
    torch.save(sd, path)
    loaded = load_dinov2(path)
    assert not any(p.requires_grad for p in loaded.parameters())
    x = torch.rand(2, 3, 56, 70)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x), random_dino(x), atol=0, rtol=0)
    assert loaded(x).shape == (2, 384, 4, 5)


def to_hf_names(sd):
    hf = {}
    for k, v in sd.items():
        if k.startswith("blocks."):
            _, i, rest = k.split(".", 2)
            pre = f"encoder.layer.{i}."
            if rest.startswith("attn.qkv."):
                kind = rest.split(".")[-1]
                q, kk, vv = v.chunk(3)
                hf[pre + f"attention.attention.query.{kind}"] = q
                hf[pre + f"attention.attention.key.{kind}"] = kk
                hf[pre + f"attention.attention.value.{kind}"] = vv
            elif rest.startswith("attn.proj."):
                hf[pre + "attention.output.dense." + rest.split(".")[-1]] = v
            elif rest.startswith("ls"):
                hf[pre + f"layer_scale{rest[2]}.lambda1"] = v
            else:
                hf[pre + rest] = v  # norm1/norm2/mlp.fc1/mlp.fc2 keep their names
        else:
            hf[{"cls_token": "embeddings.cls_token", "mask_token": "embeddings.mask_token",
                "register_tokens": "embeddings.register_tokens",
                "pos_embed": "embeddings.position_embeddings",
                "patch_embed.proj.weight": "embeddings.patch_embeddings.projection.weight",
                "patch_embed.proj.bias": "embeddings.patch_embeddings.projection.bias",
                "norm.weight": "layernorm.weight", "norm.bias": "layernorm.bias"}[k]] = v
    return hf


def test_hugging_face_layout_is_mapped(tmp_path, random_dino):
    from safetensors.torch import save_file
    hf = to_hf_names(random_dino.state_dict())
    path = tmp_path / "model.safetensors"
    save_file({k: v.contiguous() for k, v in hf.items()}, str(path))
    loaded = load_dinov2(path)
    x = torch.rand(1, 3, 42, 42)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x), random_dino(x), atol=0, rtol=0)


def test_missing_weights_error_names_path_and_field(monkeypatch, tmp_path):
    missing = tmp_path / "nope.pth"
    with pytest.raises(DinoWeightsMissing) as err:
        load_dinov2(missing)
    msg = str(err.value)
    assert str(missing) in msg and "model.dino_weights" in msg and "HC_DINO_WEIGHTS" in msg
    assert "dinov2_vits14_reg4_pretrain.pth" in msg
    monkeypatch.delenv("HC_DINO_WEIGHTS", raising=False)
    with pytest.raises(DinoWeightsMissing, match="model.dino_weights"):
        HumanCrafter(tiny_config(["model.dino_random_init=false"]))


def test_env_var_fallback(monkeypatch, tmp_path, random_dino):
    path = tmp_path / "w.pth"
    torch.save(random_dino.state_dict(), path)
    monkeypatch.setenv("HC_DINO_WEIGHTS", str(path))
    model = HumanCrafter(tiny_config(["model.dino_random_init=false"]))
    x = torch.rand(1, 3, 28, 28)
    with torch.no_grad():
        torch.testing.assert_close(model.dino(x), random_dino(x), atol=0, rtol=0)


def test_wrong_state_dict_is_rejected(tmp_path):
    path = tmp_path / "bad.pth"
    torch.save({"foo": torch.zeros(1)}, path)
    with pytest.raises(ValueError, match="not a DINOv2"):
        load_dinov2(path)


def test_position_embedding_resizing(random_dino):
    assert random_dino.interpolate_pos_encoding(37, 37) is random_dino.pos_embed
    pe = random_dino.interpolate_pos_encoding(16, 20)
    assert pe.shape == (1, 1 + 16 * 20, 384)
    torch.testing.assert_close(pe[:, 0], random_dino.pos_embed[:, 0])
    with pytest.raises(ValueError, match="multiples of 14"):
        random_dino(torch.rand(1, 3, 30, 28))
    # resizing to a grid gives exactly that token map
    assert random_dino(torch.rand(1, 3, 64, 48), grid=(4, 3)).shape == (1, 384, 4, 3)


def test_matches_hugging_face_dinov2_with_registers(tmp_path):
    """Our ViT against transformers' Dinov2WithRegistersModel holding the same random weights
    (every parameter randomised, layer scales and norms included), saved by HF as safetensors
    and loaded through our key mapping. HF takes ImageNet-normalised pixels (its image processor
    is not used); ours takes [0, 1] RGB and normalises itself. The pretraining grid (518 px,
    37 x 37 tokens) needs no position-embedding resizing, where the two libraries' rules differ
    (Meta's scale factor (n + 0.1) / 37 here, HF: exact size with antialiasing)."""
    transformers = pytest.importorskip("transformers")
    cfg = transformers.Dinov2WithRegistersConfig(
        hidden_size=384, num_hidden_layers=12, num_attention_heads=6, mlp_ratio=4,
        num_register_tokens=4, image_size=518, patch_size=14, layer_norm_eps=1e-6)
    torch.manual_seed(0)
    hf = transformers.Dinov2WithRegistersModel(cfg).eval()
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for name, p in hf.named_parameters():
            if "lambda1" in name:
                p.copy_(0.2 + 0.8 * torch.rand(p.shape, generator=g))
            elif "norm" in name and name.endswith("weight"):
                p.copy_(1 + 0.2 * torch.randn(p.shape, generator=g))
            else:
                p.copy_(0.05 * torch.randn(p.shape, generator=g))
    hf.save_pretrained(tmp_path)
    ours = load_dinov2(tmp_path / "model.safetensors")
    img = torch.rand(1, 3, 518, 518, generator=g)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.no_grad():
        want = hf(pixel_values=(img - mean) / std).last_hidden_state[:, 1 + 4:]   # patch tokens
        got = ours(img)
    assert got.shape == (1, 384, 37, 37)
    torch.testing.assert_close(got.flatten(2).transpose(1, 2), want, atol=2e-4, rtol=1e-4)
