"""User data printed by the CLI is never parsed as rich markup (issue 27, item 1): a `[/red]` in
a file name, a camera name or a reason used to raise MarkupError mid-run and cut bracketed text
out of every message."""
import json
import shutil

from typer.testing import CliRunner

from hcdata.cli import app
from hcdata.cli.common import say, text

runner = CliRunner()


def test_say_prints_brackets_verbatim(capsys):
    msg = "K is not a pinhole matrix ([[nan, 0.0], [0.0, 1.0]]) [/red] [bold]x[/bold]"
    say(("FAILED", "red"), f" cam[/red]: {msg}")
    assert capsys.readouterr().err.strip() == f"FAILED cam[/red]: {msg}"
    assert text("[/]", ("[b]", "bold")).plain == "[/][b]"


def test_render_survives_markup_in_a_scan_file(sample_scans, tmp_path):
    scans = tmp_path / "scans"
    shutil.copytree(sample_scans / "synth_000_000", scans / "good")
    bad = scans / "zz_bad"
    bad.mkdir()
    # an OBJ naming a material library with markup in it, and no geometry: it fails, alone
    (bad / "mesh.obj").write_text("mtllib [/red].mtl\nusemtl [bold]\n")
    out = tmp_path / "renders"
    res = runner.invoke(app, ["render", str(scans), "--out", str(out), "--size", "32"])
    assert res.exit_code == 0, res.output
    assert res.exception is None
    assert "1 rendered" in res.output and "1 failed" in res.output
    fails = json.loads((out / "failures.json").read_text())
    assert [f["scan_id"] for f in fails] == ["zz_bad"]
    assert "FAILED zz_bad:" in res.output and "[/red].mtl" in res.output


def test_render_reason_with_markup_is_printed_whole(sample_scans, tmp_path, monkeypatch):
    import hcdata.render as render_pkg
    from hcdata.render.run import ScanResult

    reason = "K is not a pinhole matrix ([[nan, 0], [0, 1]]) in intri.yml camera [/red]"

    def fake_render_all(sources, out, opts, workers=1, force=False, on_result=None):
        on_result(ScanResult("s[/]", "failed", reason=reason), 1, 1)
        return []

    monkeypatch.setattr(render_pkg, "render_all", fake_render_all)
    res = runner.invoke(app, ["render", str(sample_scans), "--out", str(tmp_path / "r"), "--size", "32"])
    assert res.exception is None, res.output
    assert f"s[/]: {reason}" in " ".join(res.output.split())
