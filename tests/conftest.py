"""Shared fixtures: synthetic scans and their renders, built once per test session."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("PYGLET_HEADLESS", "1")

# Tests never see the user's installed models (`hcdata models`): the models folder is an empty
# temporary one. Only tests/test_models_real.py looks at the real one (REAL_MODELS_DIR).
from hcdata.models.store import ENV_DIR as _MODELS_ENV, models_root as _models_root  # noqa: E402

REAL_MODELS_DIR = _models_root()
os.environ[_MODELS_ENV] = __import__("tempfile").mkdtemp(prefix="hcdata-test-models-")

TEST_BODY = Path(__file__).resolve().parent / "data" / "body"  # CC BY 4.0, see its README.md
TEST_SIZE = 128


def small_rig(size: int = TEST_SIZE):
    from hcdata.render.rig import RigConfig

    return RigConfig(width=size, height=size)


@pytest.fixture(scope="session")
def body_mesh_dir() -> Path:
    assert TEST_BODY.is_dir(), f"test meshes missing: {TEST_BODY}"
    return TEST_BODY


@pytest.fixture(scope="session")
def sample_scans(tmp_path_factory) -> Path:
    """Three synthetic humans: SMPL male PLY, SMPL female PLY, SMPL-X textured OBJ."""
    from hcdata.synth import write_samples

    root = tmp_path_factory.mktemp("samples")
    write_samples(root, 3, seed=0)
    return root


@pytest.fixture(scope="session")
def rendered(sample_scans, tmp_path_factory) -> Path:
    """The synthetic samples rendered with the full 36-view rig at 128²."""
    from hcdata.render import RenderOptions, render_all
    from hcdata.scans import discover_scans

    out = tmp_path_factory.mktemp("renders")
    results = render_all(discover_scans(sample_scans), out, RenderOptions(rig=small_rig(), lit=True))
    assert all(r.status == "rendered" for r in results), [(r.scan_id, r.reason) for r in results]
    return out


@pytest.fixture(scope="session")
def body_as_scan(body_mesh_dir, tmp_path_factory) -> list[Path]:
    """The SMPL male and SMPL-X neutral test meshes, each used as its own scan and as its own
    body, rendered."""
    from hcdata.render import RenderOptions, render_all
    from hcdata.scans import discover_scans

    scans = tmp_path_factory.mktemp("bodyscan")
    for name in ("human_man", "human_neutral"):
        d = scans / name
        d.mkdir()
        shutil.copy(body_mesh_dir / f"{name}.obj", d / f"{name}.obj")
        shutil.copy(body_mesh_dir / f"{name}.obj", d / "body.obj")
    out = tmp_path_factory.mktemp("bodyscan_renders")
    results = render_all(discover_scans(scans), out, RenderOptions(rig=small_rig()))
    assert all(r.status == "rendered" for r in results), [r.reason for r in results]
    return [out / "human_man", out / "human_neutral"]


@pytest.fixture(scope="session")
def rendered64(sample_scans, tmp_path_factory) -> Path:
    """The three synthetic samples at 64² (36 views, no lit pass), six views of each labelled
    from its gt_labels pass: the renders of the fault reproductions (tests/test_faults_*.py)."""
    from hcdata.render import RenderOptions, render_all
    from hcdata.scans import discover_scans

    out = tmp_path_factory.mktemp("renders64")
    results = render_all(discover_scans(sample_scans), out, RenderOptions(rig=small_rig(64)))
    assert all(r.status == "rendered" for r in results), [(r.scan_id, r.reason) for r in results]
    for d in sorted(p for p in out.iterdir() if p.is_dir()):
        (d / "labels").mkdir()
        for v in ("full_000", "full_003", "full_006", "full_009", "upper_000", "upper_006"):
            shutil.copy(d / "gt_labels" / f"{v}.png", d / "labels" / f"{v}.png")
    return out
