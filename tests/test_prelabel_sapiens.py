"""The Sapiens pre-label engine with tiny models of the same I/O (1×3×1024×768 normalized RGB in,
1×28×512×384 logits out), as TorchScript and ONNX, built here.

The tiny model scores each class by closeness to its palette colour, undoing the Sapiens
normalization with the numbers typed in from Meta's lite/demo/vis_seg.py: so it labels a
render painted in palette colours correctly only if the runner sends RGB (not BGR), normalizes
as Sapiens does, letterboxes, and maps the half-resolution logits back to the right pixels."""
from __future__ import annotations

import hashlib
import json
import shutil

import numpy as np
import pytest
import torch

from hcdata import format as fmt
from hcdata.classes import PALETTE, CLASS_ID
from hcdata.renders import list_scans, load_scan

from annotate.prelabel.sapiens import Letterbox, PrelabelError, SapiensSegmenter, preprocess

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::torch.jit.TracerWarning")

MEAN = (123.5, 116.5, 103.5)  # facebookresearch/sapiens lite/demo/vis_seg.py
STD = (58.5, 57.0, 57.5)


class PaletteSeg(torch.nn.Module):
    def __init__(self):
        super().__init__()
        c = torch.tensor(PALETTE, dtype=torch.float32)  # 28×3 RGB
        mean, std = torch.tensor(MEAN), torch.tensor(STD)
        # -|x - c|² = 2 x·c - |c|² - |x|²; with x = n·std + mean it is linear in the input n.
        self.conv = torch.nn.Conv2d(3, 28, 1)
        with torch.no_grad():
            self.conv.weight.copy_((2 * c * std)[:, :, None, None])
            self.conv.bias.copy_(2 * (c * mean).sum(1) - (c * c).sum(1))

    def forward(self, x):
        torch._assert(x.shape[2] == 1024 and x.shape[3] == 768, "input must be N×3×1024×768")
        return torch.nn.functional.avg_pool2d(self.conv(x), 2)  # 512×384, like the released heads


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    d = tmp_path_factory.mktemp("sapiens")
    m = PaletteSeg().eval()
    ts = d / "tiny_seg_torchscript.pt2"
    torch.jit.script(m).save(str(ts))
    onnx = d / "tiny_seg.onnx"
    torch.onnx.export(m, torch.zeros(1, 3, 1024, 768), str(onnx), dynamo=False, opset_version=17,
                      input_names=["input"], output_names=["logits"])
    return {"torchscript": ts, "onnx": onnx}


def painted(h=128, w=128):
    """A render-like image: black background, blocks of a few classes' palette colours."""
    lab = np.zeros((h, w), np.uint8)
    blocks = [("Hair", 10, 30, 40, 90), ("Upper_Clothing", 30, 80, 20, 110), ("Left_Hand", 80, 100, 20, 50),
              ("Lower_Clothing", 80, 120, 60, 100)]
    for name, y0, y1, x0, x1 in blocks:
        lab[y0 * h // 128:y1 * h // 128, x0 * w // 128:x1 * w // 128] = CLASS_ID[name]
    rgb = np.where(lab[..., None] > 0, PALETTE[lab], 0).astype(np.uint8)
    return rgb, lab


def _interior(lab):
    from scipy.ndimage import maximum_filter, minimum_filter

    return maximum_filter(lab, 7) == minimum_filter(lab, 7)


def test_letterbox_known_geometry_and_round_trip():
    b = Letterbox.fit((128, 128))
    assert (b.scale, b.top, b.left, b.size_hw) == (6.0, 128, 0, (768, 768))
    b = Letterbox.fit((200, 100))  # portrait: height-limited, bars left and right
    assert (b.scale, b.top, b.left, b.size_hw) == (5.12, 0, 128, (1024, 512))
    y, x = np.mgrid[0:128, 0:128].astype(np.float32)
    img = np.stack([x, y, x + y], -1)
    box = Letterbox.fit((128, 128))
    framed = box.apply(img, fill=-1)
    assert framed.shape == (1024, 768, 3)
    assert (framed[:128] == -1).all() and (framed[896:] == -1).all() and (framed[128:896] != -1).all()
    # a ramp comes back exactly (bilinear is exact on linear data) from the full frame ...
    back = box.invert(framed)
    np.testing.assert_allclose(back[1:-1, 1:-1], img[1:-1, 1:-1], atol=1e-3)
    # ... and from a half-resolution frame like the model's logits
    import cv2

    half = cv2.resize(framed, (384, 512), interpolation=cv2.INTER_AREA)
    np.testing.assert_allclose(box.invert(half)[2:-2, 2:-2], img[2:-2, 2:-2], atol=1e-3)


def test_preprocess_normalization_by_hand():
    rgb = np.zeros((128, 128, 3), np.uint8)
    rgb[60:68, 60:68] = (255, 0, 128)
    x = preprocess(rgb, Letterbox.fit((128, 128)))
    assert x.shape == (1, 3, 1024, 768) and x.dtype == np.float32
    # pixel (64, 64) -> frame rows 128 + 6*64 .. (+6), cols 6*64 ..; inside a uniform block exact
    px = x[0, :, 128 + 64 * 6 + 3, 64 * 6 + 3]
    np.testing.assert_allclose(px, [(255 - 123.5) / 58.5, (0 - 116.5) / 57.0, (128 - 103.5) / 57.5], rtol=1e-5)
    np.testing.assert_allclose(x[0, :, 0, 0], [-123.5 / 58.5, -116.5 / 57.0, -103.5 / 57.5], rtol=1e-5)  # black bar


@pytest.mark.parametrize("kind", ["torchscript", "onnx"])
@pytest.mark.parametrize("hw", [(128, 128), (96, 160)])
def test_tiny_model_labels_painted_render(tiny_models, kind, hw):
    model = SapiensSegmenter.load(tiny_models[kind])
    assert model.kind == kind
    rgb, lab = painted(*hw)
    pred = model.predict(rgb)
    assert pred.shape == hw and pred.dtype == np.uint8
    inner = _interior(lab)
    assert inner.mean() > 0.5
    np.testing.assert_array_equal(pred[inner], lab[inner])


def test_bad_model_one_line(tmp_path):
    bad = tmp_path / "junk.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(PrelabelError, match="junk.onnx"):
        SapiensSegmenter.load(bad)
    with pytest.raises(PrelabelError, match="not found"):
        SapiensSegmenter.load(tmp_path / "missing_torchscript.pt2")
    wrong = tmp_path / "wrong_torchscript.pt2"
    torch.jit.script(torch.nn.Conv2d(3, 5, 1)).save(str(wrong))  # 5 classes, not 28
    with pytest.raises(PrelabelError, match=r"expected \[1, 28"):
        SapiensSegmenter.load(wrong).predict(np.zeros((32, 32, 3), np.uint8))


def test_cli_prelabel_and_auto_record(rendered, tiny_models, tmp_path):
    import typer
    from typer.testing import CliRunner

    from annotate.cli import annotate_command

    app = typer.Typer()
    app.command()(annotate_command)
    src = list_scans(rendered)[0]
    shutil.copytree(src, tmp_path / "r" / src.name)
    scan_dir = tmp_path / "r" / src.name
    scan = load_scan(scan_dir)
    args = ["--scan", src.name, "--renders", str(tmp_path / "r"), "--auto", "--views", "full_000,full_006"]
    # --auto alone: the garment-aware prior pass, recorded as such
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    rec = json.loads((scan_dir / "annotation" / "record.json").read_text())
    assert rec["label_source"] == "auto" and rec["prelabel"] == {"source": "garment", "model": None, "sha256": None}
    for v in ("full_000", "full_006"):
        alpha, prior = scan.read(v, "alpha") > 0, scan.read(v, "prior")
        lab = fmt.read_png(fmt.label_path(scan_dir, v))
        assert (lab[~alpha] == 0).all() and np.array_equal(lab[alpha], prior[alpha])
    # --prelabel: the model's map; its path and sha256 recorded
    r = CliRunner().invoke(app, args + ["--prelabel", str(tiny_models["onnx"])])
    assert r.exit_code == 0, r.output
    rec = json.loads((scan_dir / "annotation" / "record.json").read_text())
    sha = hashlib.sha256(tiny_models["onnx"].read_bytes()).hexdigest()
    assert rec["prelabel"]["source"] == "sapiens" and rec["prelabel"]["sha256"] == sha
    assert rec["prelabel"]["model"] == str(tiny_models["onnx"])
    model = SapiensSegmenter.load(tiny_models["torchscript"])  # the other export: same answer
    for v in ("full_000", "full_006"):
        alpha = scan.read(v, "alpha") > 0
        pred = model.predict(scan.read(v, "rgb"))
        lab = fmt.read_png(fmt.label_path(scan_dir, v))
        assert (lab[~alpha] == 0).all()
        on = alpha & (pred != 0)
        assert on.any() and np.array_equal(lab[on], pred[on]) and (lab[alpha & (pred == 0)] == 255).all()
    # a broken model file: one line, exit 2, labels untouched
    before = fmt.label_path(scan_dir, "full_000").read_bytes()
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"xx")
    r = CliRunner().invoke(app, args + ["--prelabel", str(junk)])
    assert r.exit_code == 2 and "junk.onnx" in r.output
    assert fmt.label_path(scan_dir, "full_000").read_bytes() == before
