"""Issue 21, reproduction 10: every --prelabel failure is one line naming the model file, the
input contract (N×3×1024×768 float) is checked at load, and no torch warnings are printed."""
from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from annotate.prelabel.sapiens import PrelabelError, SapiensSegmenter

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::torch.jit.TracerWarning",
                                        "ignore::UserWarning")


class Seg(torch.nn.Module):
    """28 logits at half resolution; asserts the size it was made for, as real exports do."""

    def __init__(self, hw=(1024, 768)):
        super().__init__()
        self.hw = hw
        self.conv = torch.nn.Conv2d(3, 28, 1)

    def forward(self, x):
        torch._assert(x.shape[2] == self.hw[0] and x.shape[3] == self.hw[1], "wrong input size")
        return torch.nn.functional.avg_pool2d(self.conv(x), 2)


def _one_line(e: pytest.ExceptionInfo, path) -> str:
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg, msg
    return msg


def test_onnx_with_a_fixed_small_input_is_refused_at_load(tmp_path):
    p = tmp_path / "small.onnx"
    torch.onnx.export(Seg((64, 64)).eval(), torch.zeros(1, 3, 64, 64), str(p), dynamo=False,
                      opset_version=17, input_names=["input"], output_names=["logits"])
    with pytest.raises(PrelabelError) as e:
        SapiensSegmenter.load(p)
    assert "model input 1×3×64×64 float32, expected N×3×1024×768" in _one_line(e, p)


def test_torch_export_for_another_size_is_refused_at_load(tmp_path, capfd):
    p = tmp_path / "small_export.pt2"
    ep = torch.export.export(Seg((64, 48)).eval(), (torch.zeros(1, 3, 64, 48),))
    torch.export.save(ep, str(p))
    capfd.readouterr()
    with pytest.raises(PrelabelError) as e:
        SapiensSegmenter.load(p)
    assert "model input 1×3×64×48 float32" in _one_line(e, p)
    assert capfd.readouterr().err == ""  # no export warnings before the line


def test_a_failure_while_running_is_one_line(tmp_path):
    p = tmp_path / "small_torchscript.pt2"
    torch.jit.script(Seg((64, 48)).eval()).save(str(p))  # TorchScript declares no input shape
    model = SapiensSegmenter.load(p)
    with pytest.raises(PrelabelError) as e:
        model.predict(np.zeros((32, 32, 3), np.uint8))
    msg = _one_line(e, p)
    assert "the model failed on a 1×3×1024×768 float32 input" in msg and "wrong input size" in msg


def test_a_damaged_torchscript_says_what_is_wrong(tmp_path):
    """data.pkl replaced by a pickle of an unknown class: main said "(RuntimeError: )"."""
    good = tmp_path / "good_torchscript.pt2"
    torch.jit.script(Seg().eval()).save(str(good))
    bad = tmp_path / "bad_torchscript.pt2"
    with zipfile.ZipFile(good) as zin, zipfile.ZipFile(bad, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            zout.writestr(item, b"\x80\x02c__torch__\nMissing\n)\x81}b." if item.filename.endswith("data.pkl") else data)
    with pytest.raises(PrelabelError) as e:
        SapiensSegmenter.load(bad)
    msg = _one_line(e, bad)
    assert "(RuntimeError: )" not in msg and "__torch__.Missing" in msg


def test_torch_file_failures_print_nothing_else(tmp_path):
    """A file torch cannot read: one line on stderr, not torch.export's 24-32 lines of warnings
    first (a subprocess: pytest's own log capture would hide them)."""
    junk = tmp_path / "junk.pt2"
    junk.write_bytes(b"\x00" * 5000)
    code = ("import sys\nfrom annotate.prelabel.sapiens import SapiensSegmenter, PrelabelError\n"
            "try:\n    SapiensSegmenter.load(sys.argv[1])\nexcept PrelabelError as e:\n    print(e, file=sys.stderr)\n")
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]), OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-c", code, str(junk)], env=env, capture_output=True, text=True, timeout=120)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and str(junk) in lines[0], r.stderr[-3000:]
