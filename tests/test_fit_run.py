"""`hcdata fit` as a stage: where the fitted body is found, render picking it up, the refusals,
and (with the pose model from `make setup`) the whole run on a synthetic human without its body."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from hcdata.fit.keypoints import MODEL_FILE, Keypoints2D
from hcdata.scans import discover_scans
from hcdata.scans.discover import FIT_BODY_FILE, FIT_REPORT_FILE
from hcdata.synth import make_human, write_human


def _human(root: Path, sid="h0", seed=0, keep_body=False) -> Path:
    d = write_human(root, sid, make_human(seed, "smpl_male"), textured=False)
    if not keep_body:
        (d / "body.obj").rename(d / FIT_BODY_FILE)
        (d / FIT_REPORT_FILE).write_text(json.dumps({"status": "fitted", "model": "anny",
                                                     "model_version": "0.6.2", "tool": {"version": "t"}}))
    return d


def test_discovery_finds_the_fitted_body_and_a_supplied_one_wins(tmp_path):
    d = _human(tmp_path / "scans")
    (s,) = discover_scans(tmp_path / "scans")
    assert s.error is None and s.body_path == d / FIT_BODY_FILE and s.body_kind_hint == "mesh"
    shutil.copy(d / FIT_BODY_FILE, d / "body.obj")  # the user adds their own fit later
    (s,) = discover_scans(tmp_path / "scans")
    assert s.error is None and s.body_path == d / "body.obj"


def test_fit_report_is_never_taken_for_body_params(tmp_path):
    # 2K2K layout: <id>/<id>.ply and a json would be the SMPL-X params; the fit report is not
    d = _human(tmp_path / "scans")
    (s,) = discover_scans(tmp_path / "scans")
    assert s.body_path.name == FIT_BODY_FILE
    (d / FIT_BODY_FILE).unlink()
    (s,) = discover_scans(tmp_path / "scans")
    assert s.error is None and s.body_path is None


def test_render_uses_the_fitted_body_and_records_its_origin(tmp_path):
    from hcdata.render import RenderOptions, render_all
    from hcdata.render.rig import RigConfig
    from hcdata.renders import load_scan

    _human(tmp_path / "scans")
    (r,) = render_all(discover_scans(tmp_path / "scans"), tmp_path / "renders",
                      RenderOptions(rig=RigConfig(width=64, height=64)))
    assert r.status == "rendered", r.reason
    scan = load_scan(tmp_path / "renders" / "h0")
    assert "parts" in scan.passes and "prior" in scan.passes
    meta = json.loads((tmp_path / "renders" / "h0" / "meta.json").read_text())
    assert meta["source"]["body"]["origin"] == "hcdata fit" and meta["source"]["body"]["model"] == "anny"
    assert meta["body"]["origin"] == "hcdata fit" and not meta["body"]["misaligned"]


class _FakeDetector:
    def __init__(self, fn):
        self.fn, self.i = fn, 0

    def detect(self, rgb, alpha):
        self.i += 1
        return self.fn(self.i - 1)


def _fit_one(tmp_path, monkeypatch, detector):
    import hcdata.fit.run as run

    d = _human(tmp_path / "scans", keep_body=True)
    (d / "body.obj").unlink()
    monkeypatch.setattr(run, "_DETECTOR", detector)
    (src,) = discover_scans(tmp_path / "scans")
    res = run.fit_one(src, run.FitOptions(size=64), renderer=None)
    return d, res


def test_refused_when_no_person_is_found(tmp_path, monkeypatch):
    d, res = _fit_one(tmp_path, monkeypatch, _FakeDetector(lambda i: None))
    assert res.status == "refused" and res.reason.startswith("no person found")
    rep = json.loads((d / FIT_REPORT_FILE).read_text())
    assert rep["status"] == "refused" and rep["views_with_pose"] == 0
    assert not (d / FIT_BODY_FILE).exists()
    (src,) = discover_scans(tmp_path / "scans")
    assert src.body_path is None


def test_refused_when_the_views_disagree(tmp_path, monkeypatch):
    rng = np.random.default_rng(0)
    det = _FakeDetector(lambda i: Keypoints2D(rng.uniform(0, 64, (17, 2)), np.full(17, 0.9), 1.0))
    d, res = _fit_one(tmp_path, monkeypatch, det)
    assert res.status == "refused" and res.reason.startswith("views disagree"), res.reason
    assert not (d / FIT_BODY_FILE).exists()


def test_resumable_and_supplied_bodies_left_alone(tmp_path, monkeypatch):
    import hcdata.fit.run as run

    d, res = _fit_one(tmp_path, monkeypatch, _FakeDetector(lambda i: None))
    (src,) = discover_scans(tmp_path / "scans")
    assert run.fit_one(src, run.FitOptions(size=64)).status == "skipped"  # already refused
    _human(tmp_path / "scans", "h1", keep_body=True)
    src = [s for s in discover_scans(tmp_path / "scans") if s.scan_id == "h1"][0]
    r = run.fit_one(src, run.FitOptions(size=64))
    assert r.status == "skipped" and r.reason.startswith("has a body")


def test_a_changed_mesh_is_refitted_not_skipped(tmp_path, monkeypatch):
    """Issue 27: fit skipped a scan as already fitted/refused after its mesh changed. The report
    stores mesh_sha256; another mesh is fitted again, and the line says why."""
    import hashlib

    import hcdata.fit.run as run

    d, res = _fit_one(tmp_path, monkeypatch, _FakeDetector(lambda i: None))
    assert res.status == "refused"
    import trimesh

    (src,) = discover_scans(tmp_path / "scans")
    mesh = Path(src.mesh_path)
    m = trimesh.load(mesh, process=False)
    m.vertices = m.vertices * 1.001  # the scan was re-exported, slightly different
    mesh.write_bytes(m.export(file_type=mesh.suffix[1:]))
    r = run.fit_one(src, run.FitOptions(size=64))
    assert r.status == "refused" and "the mesh changed since it was refused" in r.reason, r.reason
    assert "refitted" in r.reason and "no person found" in r.reason
    rep = json.loads((d / FIT_REPORT_FILE).read_text())
    assert rep["mesh_sha256"] == hashlib.sha256(mesh.read_bytes()).hexdigest()
    assert rep["reason"].startswith("no person found")  # the report keeps the verdict alone
    assert run.fit_one(src, run.FitOptions(size=64)).status == "skipped"  # same mesh again


def _litert() -> bool:
    import importlib.util

    return importlib.util.find_spec("ai_edge_litert") is not None


@pytest.mark.slow
@pytest.mark.skipif(not MODEL_FILE.is_file(), reason="pose model absent: `make setup` fetches it "
                    "(tools/fetch_pose_model.py)")
@pytest.mark.skipif(not _litert(), reason="LiteRT absent: pip install ai-edge-litert==2.3.0 (extra 'fit')")
def test_fit_end_to_end_with_the_pose_model(tmp_path):
    """Real MediaPipe keypoints on the renders of a synthetic human, stand-in SMPL (no Anny
    build in tests): a body is written, it is not misaligned, and it lies near the true one."""
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from _fit_fixtures import template_smpl

    from hcdata.body import load_body
    from hcdata.fit.run import FitOptions, fit_all
    from hcdata.fit.fitter import FitConfig

    models = tmp_path / "models"
    models.mkdir()
    np.savez(models / "SMPL_NEUTRAL.npz", **template_smpl())
    d = _human(tmp_path / "scans", keep_body=True)
    (d / "body.obj").rename(tmp_path / "true_body.obj")
    opts = FitOptions(model="smpl", body_models=models, size=256,
                      fit=FitConfig(kp_iters=400, surf_iters=60, n_body_points=1500))
    (res,) = fit_all(discover_scans(tmp_path / "scans"), opts)
    assert res.status == "fitted", res.reason
    rep = json.loads((d / FIT_REPORT_FILE).read_text())
    assert rep["views_with_pose"] >= 15 and not rep["misaligned"]
    fitted, true = load_body(d / FIT_BODY_FILE), load_body(tmp_path / "true_body.obj")
    h = np.ptp(true.vertices[:, 1])
    err = np.linalg.norm(fitted.vertices - true.vertices, axis=1).mean() / h * 1750
    assert err < 60, err  # mm at 1.75 m; same topology, so vertex to vertex
    (src,) = discover_scans(tmp_path / "scans")
    assert src.body_path == d / FIT_BODY_FILE


def test_pack_counts_scans_without_body_or_labels(tmp_path):
    from hcdata.render import RenderOptions, render_all
    from hcdata.render.rig import RigConfig
    from hcdata.shards.pack import pack

    _human(tmp_path / "scans")  # a fitted body, no labels
    d = _human(tmp_path / "scans", "h1", keep_body=True)
    (d / "body.obj").unlink()  # no body at all
    render_all(discover_scans(tmp_path / "scans"), tmp_path / "renders",
               RenderOptions(rig=RigConfig(width=64, height=64)))
    rep = pack(tmp_path / "renders", tmp_path / "shards", progress=False)
    assert rep.no_body == ["h1"] and sorted(rep.no_labels) == ["h0", "h1"]
    text = "\n".join(rep.lines())
    assert "1 of 2 packed scans have no body prior" in text and "2 of 2 packed scans have no labelled pixel" in text
    # the manifest says where each body came from (the fit report beside body_fit.obj names the model)
    bodies = {sid: e["body"] for sid, e in json.loads((tmp_path / "shards" / "index.json").read_text())["scans"].items()}
    assert bodies["h1"] == {"origin": "none"}
    fit_rep = json.loads((tmp_path / "scans" / "h0" / FIT_REPORT_FILE).read_text())
    assert bodies["h0"]["origin"] == "hcdata fit" and bodies["h0"]["model"] == fit_rep["model"]
    assert bodies["h0"]["scan_to_body_median"] >= 0 and bodies["h0"]["misaligned"] is False


def test_annotate_auto_without_a_body_says_what_to_run(tmp_path):
    from typer.testing import CliRunner

    from hcdata.cli import app
    from hcdata.render import RenderOptions, render_all
    from hcdata.render.rig import RigConfig

    _human(tmp_path / "scans", keep_body=True)
    render_all(discover_scans(tmp_path / "scans"), tmp_path / "renders",
               RenderOptions(rig=RigConfig(width=64, height=64), no_body=True))
    r = CliRunner().invoke(app, ["annotate", "--renders", str(tmp_path / "renders"), "--auto"])
    assert r.exit_code == 1  # none labelled (issue 27: the scans that have a prior are labelled)
    assert "hcdata fit" in r.output and "--prelabel MODEL" in r.output
    assert "labelled 0 of 1 scans" in r.output
    assert not (tmp_path / "renders" / "h0" / "labels").exists()


def test_fit_cli_one_line_per_scan(tmp_path):
    from typer.testing import CliRunner

    from hcdata.cli import app

    _human(tmp_path / "scans", keep_body=True)
    r = CliRunner().invoke(app, ["fit", str(tmp_path / "scans")])
    assert r.exit_code == 0, r.output
    assert "[1/1] h0: skipped - has a body:" in r.output and "1 skipped" in r.output
    r = CliRunner().invoke(app, ["fit", str(tmp_path / "scans"), "--model", "smplx"])
    assert r.exit_code == 2 and "--body-models" in r.output


def test_thuman_layout_finds_the_fitted_body(tmp_path):
    from hcdata.synth.humans import _obj_text

    h = make_human(0, "smpl_male")
    d = tmp_path / "THuman" / "model" / "0001"
    d.mkdir(parents=True)
    (d / "0001.obj").write_text(_obj_text(h["scan_vertices"], h["faces"]))
    (s,) = discover_scans(tmp_path / "THuman")
    assert s.layout == "thuman" and s.body_path is None
    (d / FIT_BODY_FILE).write_text(_obj_text(h["body_vertices"], h["faces"]))
    (s,) = discover_scans(tmp_path / "THuman")
    assert s.layout == "thuman" and s.body_path == d / FIT_BODY_FILE and s.body_kind_hint == "mesh"
    fits = tmp_path / "THuman" / "smplx" / "0001"
    fits.mkdir(parents=True)
    (fits / "smplx_param.pkl").write_bytes(b"")  # a supplied fit wins
    (s,) = discover_scans(tmp_path / "THuman")
    assert s.body_path == fits / "smplx_param.pkl"
