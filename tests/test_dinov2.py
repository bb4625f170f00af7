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
