"""bench/gpu_check.py's code paths on the CPU (--smoke-cpu): attention survey + parity, training
steps, rasterizer parity (dense stands in for gsplat). Keeps the CUDA script from rotting."""
import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_gpu_check_smoke_cpu(capsys):
    spec = importlib.util.spec_from_file_location("gpu_check", ROOT / "bench" / "gpu_check.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--smoke-cpu"]) == 0
    out = capsys.readouterr().out
    assert "chunked vs dense mask" in out and "[train smoke]" in out and "parity features" in out
    assert "smoke-cpu: ok" in out
