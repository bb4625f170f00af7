"""The `hcdata` command line: render / preview / synth as a user types them."""
import json
import shutil

from typer.testing import CliRunner

from hcdata.cli import app
from hcdata.renders import list_scans, load_scan

runner = CliRunner()


def test_render_cli_strict_part_and_preview(sample_scans, tmp_path):
    scans = tmp_path / "scans"
    shutil.copytree(sample_scans / "synth_000_000", scans / "good")
    (scans / "bad").mkdir()
    (scans / "bad" / "bad.ply").write_bytes(b"")
    out = tmp_path / "renders"
    res = runner.invoke(app, ["render", str(scans), "--out", str(out), "--size", "48"])
    assert res.exit_code == 0, res.output
    assert "1 rendered" in res.output and "1 failed" in res.output
    assert [f["scan_id"] for f in json.loads((out / "failures.json").read_text())] == ["bad"]
    assert load_scan(out / "good").cameras[0].width == 48
    # --strict turns the failure into exit 1; the finished scan is skipped, not redone
    res = runner.invoke(app, ["render", str(scans), "--out", str(out), "--size", "48", "--strict"])
    assert res.exit_code == 1 and "1 already done" in res.output
    # --part selects a share; a bad spec is a usage error
    res = runner.invoke(app, ["render", str(scans), "--out", str(tmp_path / "p"), "--size", "48", "--part", "1/2"])
    assert res.exit_code == 0 and [p.name for p in list_scans(tmp_path / "p")] == ["good"]
    assert runner.invoke(app, ["render", str(scans), "--part", "2/2"]).exit_code == 2
    # a broken rig file is one clear error
    rig = tmp_path / "rig.yaml"
    rig.write_text("tiers:\n  - {name: full, target: pelvis}\n")
    res = runner.invoke(app, ["render", str(scans), "--out", str(tmp_path / "r"), "--rig", str(rig)])
    assert res.exit_code == 2 and "rig" in res.output
    # preview writes a contact sheet
    sheet = tmp_path / "sheet.png"
    res = runner.invoke(app, ["preview", str(out / "good"), "--out", str(sheet), "--cell", "32"])
    assert res.exit_code == 0 and sheet.stat().st_size > 1000


def test_synth_cli_is_deterministic(tmp_path):
    for d in ("a", "b"):
        assert runner.invoke(app, ["synth", "--out", str(tmp_path / d), "-n", "2", "--seed", "4"]).exit_code == 0
    for f in (tmp_path / "a").rglob("*.*"):
        assert f.read_bytes() == (tmp_path / "b" / f.relative_to(tmp_path / "a")).read_bytes(), f
