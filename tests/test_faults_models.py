"""Issue 27 (models): a damaged model of the right size, and checkpoints that are not checkpoints.
A tiny SAM-shaped model (tests/_model_fixtures.py) stands in for MobileSAM: no network, no real
model."""
from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from hcdata.cli import app
from hcdata.models import fetch as F
from hcdata.models import store

from _model_fixtures import photo_like, tiny_sam

IMAGES = [("a", photo_like(96, 80, 0)), ("b", photo_like(64, 64, 1))]


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    from hcdata.models.install import install_from_checkpoint

    root = tmp_path_factory.mktemp("models")
    install_from_checkpoint("mobile-sam", "tiny", Path("unused"), root, images=IMAGES, sam=tiny_sam(),
                            quiet=True, sources={"checkpoint": {"from": "test"}})
    return root


@pytest.fixture()
def models(tiny_root, tmp_path, monkeypatch):
    """A private copy of the tiny install, and $HCDATA_MODELS_DIR pointing at it."""
    root = tmp_path / "models"
    shutil.copytree(tiny_root, root)
    monkeypatch.setenv(store.ENV_DIR, str(root))
    return root


def _flip(path: Path, at: int = 100) -> None:
    with open(path, "r+b") as f:
        f.seek(at)
        b = f.read(1)
        f.seek(at)
        f.write(bytes([b[0] ^ 0x10]))


def _count_hashes(monkeypatch) -> list:
    calls = []
    real = F.sha256_file
    monkeypatch.setattr(F, "sha256_file", lambda p: calls.append(Path(p).name) or real(p))
    return calls


# ---------------------------------------------------------------- 3. damaged model, right size
def test_damaged_model_is_refused_at_load_and_the_check_is_cached(models, monkeypatch):
    """Bytes flipped in decoder.onnx (same size): annotate's engine loaded it and used it. Now the
    engine refuses it in one line; an unchanged model is hashed once, not on every load."""
    from annotate.engines import EngineError, OnnxSamEngine, make_engine

    calls = _count_hashes(monkeypatch)
    assert isinstance(make_engine(), OnnxSamEngine)  # the copy: hashed once (new inodes), recorded
    first = [c for c in calls if c.endswith(".onnx")]
    assert sorted(first[:2]) == ["decoder.onnx", "encoder.onnx"]
    calls.clear()
    m = store.installed("mobile-sam", verify=True)
    assert m is not None and calls == []  # unchanged since found good: nothing hashed
    cache = json.loads((models / "mobile-sam" / store.VERIFIED).read_text())
    man = json.loads((models / "mobile-sam" / "manifest.json").read_text())
    assert {f: v["sha256"] for f, v in cache.items()} == {f: v["sha256"] for f, v in man["files"].items()}
    dec = models / "mobile-sam" / "decoder.onnx"
    st = dec.stat()
    _flip(dec)
    os.utime(dec, ns=(st.st_atime_ns, st.st_mtime_ns))  # even with its old mtime back (ctime moved)
    assert dec.stat().st_size == st.st_size
    with pytest.raises(EngineError) as e:
        make_engine()
    assert str(e.value) == (f"{dec}: sha256 differs from its manifest (damaged); "
                            "`hcdata models get mobile-sam` repairs it")
    with pytest.raises(EngineError, match="decoder.onnx: sha256 differs"):
        make_engine(model="mobile-sam")
    _flip(dec)  # the same bytes again: good again
    calls.clear()
    assert store.installed("mobile-sam", verify=True) is not None and calls == ["decoder.onnx"]


def test_list_shows_damage_and_verify_exits_1(models):
    _flip(models / "mobile-sam" / "encoder.onnx", at=5000)
    run = CliRunner().invoke
    r = run(app, ["models", "list", "--dir", str(models)])
    assert r.exit_code == 0 and "damaged: sha256 of encoder.onnx differs from the manifest" in r.output, r.output
    r = run(app, ["models", "list", "--dir", str(models), "--verify"])
    assert r.exit_code == 1 and "error: damaged or broken: mobile-sam" in r.output, r.output
    assert "Traceback" not in r.output
    _flip(models / "mobile-sam" / "encoder.onnx", at=5000)
    r = run(app, ["models", "list", "--dir", str(models), "--verify"])
    assert r.exit_code == 0 and "yes, verified" in r.output, r.output


@pytest.mark.parametrize("damage", ["flipped", "truncated"])
def test_get_repairs_a_damaged_model(models, tmp_path, monkeypatch, damage):
    """`models get` said "already installed" for a damaged model; it now installs it again
    (fetch, export, check). The checkpoint is a local pinned file; the export builds the tiny SAM."""
    from hcdata.models import export as ex
    from hcdata.models import registry
    from hcdata.models.registry import FileSpec, ModelSpec, Source

    ck = tmp_path / "src" / "mobile_sam.pt"
    ck.parent.mkdir()
    ck.write_bytes(b"pinned checkpoint bytes")
    spec = ModelSpec("mobile-sam", "tiny", "mobile_sam", "test",
                     FileSpec(ck.name, hashlib.sha256(ck.read_bytes()).hexdigest(), ck.stat().st_size,
                              (Source(str(ck)),), "test"))
    monkeypatch.setitem(registry.KNOWN, "mobile-sam", spec)
    built = []
    monkeypatch.setattr(ex, "build_sam", lambda arch, path, wheel=None: built.append(Path(path).name) or tiny_sam())
    monkeypatch.setattr(ex, "sample_images", lambda: IMAGES)
    dec = models / "mobile-sam" / "decoder.onnx"
    if damage == "flipped":
        _flip(dec)
    else:
        dec.write_bytes(dec.read_bytes()[:-100])
    r = CliRunner().invoke(app, ["models", "get", "--dir", str(models)])
    assert r.exit_code == 0 and "Traceback" not in r.output, r.output
    assert "repairing mobile-sam: " + str(dec) in r.output and "installed " in r.output, r.output
    assert "already installed" not in r.output and built == ["mobile_sam.pt"]
    m = store.installed("mobile-sam", models, verify=True)
    assert m is not None and store.verify(m) == []
    assert m.manifest["sources"]["checkpoint"]["from"] == str(ck)  # fetched now, from the pinned source
    r = CliRunner().invoke(app, ["models", "get", "--dir", str(models)])  # now intact: left alone
    assert r.exit_code == 0 and "already installed" in r.output and built == ["mobile_sam.pt"], r.output
    if damage == "flipped":  # repaired again from the kept download: where it came from stays recorded
        _flip(dec)
        r = CliRunner().invoke(app, ["models", "get", "--dir", str(models)])
        assert r.exit_code == 0 and "repairing" in r.output and len(built) == 2, r.output
        m = store.installed("mobile-sam", models, verify=True)
        assert m.manifest["sources"]["checkpoint"]["from"] == str(ck)


def test_held_truncated_garbage_and_missing_manifest(models):
    from annotate.engines import ClassicalEngine, EngineError, make_engine

    folder = models / "mobile-sam"
    enc = folder / "encoder.onnx"
    enc.write_bytes(enc.read_bytes()[:1000])
    with pytest.raises(EngineError, match="encoder.onnx: missing or not the size its manifest records"):
        make_engine()
    good = (folder / "manifest.json").read_text()
    for files in ([1], {"encoder.onnx": 5}, {"encoder.onnx": {"size": "x"}}):  # JSON, wrong shapes
        (folder / "manifest.json").write_text(json.dumps({**json.loads(good), "files": files}))
        with pytest.raises(EngineError, match="manifest.json: its 'files' are not"):
            make_engine()
        r = CliRunner().invoke(app, ["models", "list", "--verify", "--dir", str(models)])
        assert r.exit_code == 1 and "Traceback" not in r.output and "broken" in r.output, r.output
    (folder / "manifest.json").write_bytes(b"\x00\xff garbage")
    with pytest.raises(EngineError, match="manifest.json: unreadable manifest"):
        make_engine()
    (folder / "manifest.json").unlink()
    assert isinstance(make_engine(), ClassicalEngine)  # not installed: the fallback, named as such
    with pytest.raises(EngineError, match="not installed"):
        make_engine(model="mobile-sam")


# ---------------------------------------------------------------- 9. checkpoints that are not
class _Hostile:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def _checkpoints(d: Path) -> dict[str, Path]:
    import torch

    d.mkdir(parents=True, exist_ok=True)
    out = {"random": d / "random.pt", "empty": d / "empty.pt", "pickle": d / "pickle.pt",
           "hostile": d / "hostile.pt", "list": d / "list.pt", "cut": d / "cut.pt", "keys": d / "keys.pt"}
    out["random"].write_bytes(bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8)))
    out["empty"].write_bytes(b"")
    out["pickle"].write_bytes(pickle.dumps({"a": [1, 2, 3]}, protocol=2))
    torch.save({"w": _Hostile(d / "ran.txt")}, out["hostile"])
    torch.save([torch.zeros(2)], out["list"])
    torch.save({"x": torch.zeros(3)}, out["keys"])
    out["cut"].write_bytes(out["keys"].read_bytes()[:300])
    return out


@pytest.mark.parametrize("kind", ["random", "empty", "pickle", "hostile", "list", "cut", "keys"])
def test_export_of_a_bad_checkpoint_fails_in_one_line(tmp_path, kind):
    """An 83-85-line UnpicklingError (random bytes, a pickle), `Aborted.` (an empty file): now one
    line naming the file; a pickle that would run code is refused, not run."""
    ck = _checkpoints(tmp_path / "ck")[kind]
    r = CliRunner().invoke(app, ["models", "export", "--checkpoint", str(ck), "--arch", "vit_b",
                                 "--dir", str(tmp_path / "m")])
    assert r.exit_code == 2 and "Traceback" not in r.output and "Aborted" not in r.output, r.output
    errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and errors[0].startswith(f"error: {ck}: "), r.output
    assert len(r.output.splitlines()) <= 2, r.output  # "building ..." and the error
    want = {"random": "neither a zip checkpoint nor a pickle", "empty": "empty file",
            "pickle": "RuntimeError: Invalid magic number", "hostile": "a pickle, but not tensors",
            "list": "not a state dict of tensors (a list)", "cut": "RuntimeError: PytorchStreamReader",
            "keys": "not a vit_b checkpoint (Error(s) in loading state_dict for Sam"}[kind]
    assert want in errors[0], errors[0]
    assert not (tmp_path / "ck" / "ran.txt").exists()  # the hostile pickle's code never ran
    assert not (tmp_path / "m").exists() or not any((tmp_path / "m").iterdir())


def test_load_checkpoint_reads_a_state_dict(tmp_path):
    import torch

    from hcdata.models.export import load_checkpoint

    sd = tiny_sam()[0].state_dict()
    torch.save(sd, tmp_path / "tiny.pt")
    got = load_checkpoint(tmp_path / "tiny.pt")
    assert set(got) == set(sd) and all(torch.equal(got[k], sd[k]) for k in sd)
