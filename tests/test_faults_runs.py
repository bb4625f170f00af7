"""Issue 27, items 5, 7 and 10: one bad scan never ends a run, and what a run says about it.

7. An unreadable scan folder (simulated: tests run as root, whom chmod 000 does not stop), a
   symlink loop, or a file where a folder is expected: `labels fuse`, `labels score`, `annotate
   --auto`, `report` and `pack` name that scan in one line and finish the others.
5. A scan `hcdata fit` refused: render warns and records it, pack says what to do (fit skips it),
   report flags it, and `annotate --auto` labels every other scan.
10. `annotate --auto` never loads a SAM engine (a broken install does not stop it).
"""
from __future__ import annotations

import builtins
import io
import json
import os
import shutil
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from hcdata import format as fmt
from hcdata.cli import app

sys.path.insert(0, str(Path(__file__).parent))
from _fake_renders import make_renders, write_scan  # noqa: E402

BAD = "synth_000_001"


def _unreadable(monkeypatch, folder: Path) -> None:
    """What a chmod 000 folder does to a non-root reader: the folder itself is listed in its
    parent, but stat, listing and opening anything inside it fail with EACCES."""
    inside = str(folder) + os.sep

    def guard(p, listing=False):
        if isinstance(p, int):
            return
        p = os.fsdecode(p)
        if p.startswith(inside) or (listing and p.rstrip(os.sep) == str(folder)):
            raise PermissionError(13, "Permission denied", p)

    for name in ("stat", "lstat", "scandir", "listdir", "open"):
        real = getattr(os, name)

        def f(p=".", *a, _real=real, _listing=name in ("scandir", "listdir"), **k):
            guard(p, _listing)
            return _real(p, *a, **k)
        monkeypatch.setattr(os, name, f)
    real_open = builtins.open

    def o(p, *a, **k):
        guard(p)
        return real_open(p, *a, **k)
    monkeypatch.setattr(builtins, "open", o)
    monkeypatch.setattr(io, "open", o)


def _break(R: Path, how: str, monkeypatch) -> None:
    bad = R / BAD
    if how == "unreadable":
        _unreadable(monkeypatch, bad)
    elif how == "unreadable_labels":
        _unreadable(monkeypatch, bad / "labels")
    elif how == "scan_loop":
        shutil.rmtree(bad)
        os.symlink(BAD, bad)  # a symlink to itself
    elif how == "labels_loop":
        shutil.rmtree(bad / "labels")
        os.symlink("labels", bad / "labels")
    elif how == "labels_file":
        shutil.rmtree(bad / "labels")
        (bad / "labels").write_text("not a folder")


def _clean(r, needle: str = BAD) -> list[str]:
    """No traceback, no escaped exception; the lines naming the bad scan."""
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert "Traceback" not in r.output, r.output
    return [ln for ln in r.output.splitlines() if needle in ln]


@pytest.mark.parametrize("how", ["unreadable", "unreadable_labels", "scan_loop", "labels_loop", "labels_file"])
def test_one_bad_scan_folder_never_ends_the_run(rendered64, tmp_path, monkeypatch, how):
    R = tmp_path / "R"
    shutil.copytree(rendered64, R)
    others = sorted(p.name for p in R.iterdir() if p.is_dir() and p.name != BAD)
    _break(R, how, monkeypatch)
    run = CliRunner().invoke

    r = run(app, ["labels", "fuse", str(R), "--max-pixels", "300"])
    assert len(_clean(r)) == 1 and "FAILED" in _clean(r)[0] and r.exit_code == 1, r.output
    for o in others:
        assert (R / o / fmt.FUSED_LABELS_DIR / "full_000.png").is_file()

    r = run(app, ["labels", "score", str(R), "--labels", "labels", "--max-pixels", "300"])
    assert len(_clean(r)) == 1 and "FAILED" in _clean(r)[0] and r.exit_code == 1, r.output
    for o in others:
        assert "labels" in json.loads((R / o / "annotation" / "scores.json").read_text())["sets"]

    r = run(app, ["pack", str(R), "--out", str(tmp_path / "S"), "-q"])
    assert r.exit_code == 0 and len(_clean(r)) == 1 and _clean(r)[0].startswith("skipped: "), r.output
    assert sorted(json.loads((tmp_path / "S" / "index.json").read_text())["scans"]) == others

    r = run(app, ["report", str(R), "--out", str(tmp_path / "rep")])
    assert r.exit_code == 0 and len(_clean(r)) == 1 and "failed 1" in r.output, r.output
    assert (tmp_path / "rep" / "index.html").is_file()

    r = run(app, ["annotate", "--renders", str(R), "--auto"])
    named = [ln for ln in _clean(r) if ln.startswith("skipped ")]
    assert r.exit_code == 0 and len(named) == 1, r.output
    assert f"labelled {len(others)} of {len(others) + 1} scans" in r.output
    r = run(app, ["annotate", "--renders", str(R), "--auto", "--strict"])
    assert r.exit_code == 1, r.output


def _no_prior_renders(root: Path) -> Path:
    """Three fake scans; "b" rendered without a body after `hcdata fit` refused it."""
    make_renders(root, ["a", "c"], n_views=4, n_labelled=0)
    d = write_scan(root, "b", n_views=4, n_labelled=0, body=False)
    meta = json.loads((d / fmt.META_FILE).read_text())
    meta["source"]["fit"] = {"status": "refused", "reason": "no person found: 0 of 20 views show a pose"}
    fmt.atomic_write_json(d / fmt.META_FILE, meta)
    return root


def test_auto_labels_every_scan_with_a_prior_and_lists_the_rest(tmp_path):
    R = _no_prior_renders(tmp_path / "R")
    r = CliRunner().invoke(app, ["annotate", "--renders", str(R), "--auto"])
    assert r.exit_code == 0, r.output
    for sid in ("a", "c"):
        assert (R / sid / "labels" / "full_000.png").is_file()
    assert not (R / "b" / "labels").exists()
    (line,) = [ln for ln in r.output.splitlines() if ln.startswith("skipped b")]
    assert "refused" in line and "no person found" in line and "--force" in line, line
    assert "labelled 2 of 3 scans; skipped 1: b" in r.output
    assert CliRunner().invoke(app, ["annotate", "--renders", str(R), "--auto", "--strict"]).exit_code == 1
    shutil.rmtree(R / "a")
    shutil.rmtree(R / "c")
    r = CliRunner().invoke(app, ["annotate", "--renders", str(R), "--auto"])
    assert r.exit_code == 1 and "labelled 0 of 1 scans" in r.output, r.output


def test_auto_never_loads_an_engine(tmp_path, monkeypatch):
    """A truncated SAM install makes make_engine fail; --auto does not ask for one."""
    import annotate.engines as engines
    from annotate.engines import EngineError

    def broken(*a, **k):
        raise EngineError("mobile-sam: encoder.onnx is truncated (12 of 28 MB)")
    monkeypatch.setattr(engines, "make_engine", broken)
    R = make_renders(tmp_path / "R", ["a"], n_views=4, n_labelled=0)
    r = CliRunner().invoke(app, ["annotate", "--renders", str(R), "--auto"])
    assert r.exit_code == 0, r.output
    assert (R / "a" / "labels" / "full_000.png").is_file()
    rec = json.loads((R / "a" / "annotation" / "record.json").read_text())
    assert "no engine used" in rec["engine"]["source"]
    r = CliRunner().invoke(app, ["annotate", "--renders", str(R), "--scan", "a", "--no-ui"])
    assert r.exit_code == 2 and "truncated" in r.output  # a mode that needs the engine still says so


def test_a_refused_fit_travels_to_render_pack_and_report(body_mesh_dir, tmp_path):
    from hcdata.render import RenderOptions, render_all
    from hcdata.render.rig import RigConfig
    from hcdata.report.build import build_report
    from hcdata.scans import discover_scans
    from hcdata.scans.discover import FIT_REPORT_FILE
    from hcdata.shards.pack import pack

    scans = tmp_path / "scans"
    for sid in ("ok", "refused"):
        (scans / sid).mkdir(parents=True)
        shutil.copy(body_mesh_dir / "human_man.obj", scans / sid / f"{sid}.obj")
    shutil.copy(body_mesh_dir / "human_man.obj", scans / "ok" / "body.obj")
    why = "no person found: a pose in 1 of 20 views (need 4)"
    (scans / "refused" / FIT_REPORT_FILE).write_text(json.dumps({
        "format": "hcdata-body-fit", "status": "refused", "reason": why,
        "mesh_sha256": fmt.sha256_file(scans / "refused" / "refused.obj")}))
    results = {r.scan_id: r for r in render_all(discover_scans(scans), tmp_path / "R",
                                                RenderOptions(rig=RigConfig(width=32, height=32)))}
    (w,) = [w for w in results["refused"].warnings if "refused" in w]
    assert why in w and "hcdata fit --force" in w
    assert not any("refused" in w for w in results["ok"].warnings)
    meta = json.loads((tmp_path / "R" / "refused" / fmt.META_FILE).read_text())
    assert meta["source"]["fit"] == {"status": "refused", "reason": why} and meta["body"] is None

    rep = pack(tmp_path / "R", tmp_path / "S", progress=False)
    text = "\n".join(rep.lines())
    (line,) = [ln for ln in text.splitlines() if "no body prior" in ln]
    assert "`hcdata fit` refused them (refused: " + why in line and "--force" in line and "exclude" in line
    assert "`hcdata fit` then `hcdata render` gives them one" not in text  # the advice fit would ignore

    rows = {r["id"]: r for r in build_report(tmp_path / "R", tmp_path / "rep").rows}
    assert ("fit_refused", f"fit refused: {why}") in rows["refused"]["flags"]
    assert not any(f == "fit_refused" for f, _ in rows["ok"]["flags"])

    # a fit refused after the render: the report finds it beside the source mesh
    del meta["source"]["fit"]
    fmt.atomic_write_json(tmp_path / "R" / "refused" / fmt.META_FILE, meta)
    rows = {r["id"]: r for r in build_report(tmp_path / "R", tmp_path / "rep").rows}
    assert ("fit_refused", f"fit refused: {why}") in rows["refused"]["flags"]


def test_an_id_in_two_renders_folders_is_a_clash_and_repacking_is_idempotent(tmp_path):
    """Item 8: `pack A/ B/` with scan "x" in both: B's copy is refused as an id clash naming both
    folders (not "changed"), and reruns with --repack-changed pack nothing again."""
    A = make_renders(tmp_path / "A", ["x", "a"], n_views=4)
    B = make_renders(tmp_path / "B", ["b"], n_views=4)
    write_scan(B, "x", n_views=4, n_labelled=1)  # another scan under the same id
    S = tmp_path / "S"
    run = CliRunner().invoke
    r = run(app, ["pack", str(A), str(B), "--out", str(S), "-q"])
    assert r.exit_code == 0, r.output
    (line,) = [ln for ln in r.output.splitlines() if " x" in ln or ln.startswith("skipped: x")]
    assert line.startswith("skipped: x: id clash") and str(A.resolve()) in line and str(B.resolve()) in line, line
    assert "changed" not in r.output
    index = json.loads((S / "index.json").read_text())
    assert sorted(index["scans"]) == ["a", "b", "x"] and index["scans"]["x"]["renders"] == str(A.resolve())
    shards = sorted(p.name for p in S.glob("*.h5"))
    for _ in range(3):
        r = run(app, ["pack", str(A), str(B), "--out", str(S), "-q", "--repack-changed"])
        assert r.exit_code == 0 and r.output.count("packed 0 scans") == 2, r.output
        assert "id clash" in r.output
    assert sorted(p.name for p in S.glob("*.h5")) == shards
    assert json.loads((S / "index.json").read_text())["scans"]["x"] == index["scans"]["x"]
    # B's exclusion list never drops A's scan of that id from the manifest
    (B / "exclude.txt").write_text("x not this one\n")
    r = run(app, ["pack", str(A), str(B), "--out", str(S), "-q"])
    assert "x" in json.loads((S / "index.json").read_text())["scans"], r.output
    # the packed folder moved away: its scan is no clash any more, B's copy is a changed scan
    shutil.rmtree(A / "x")
    (B / "exclude.txt").unlink()
    r = run(app, ["pack", str(B), "--out", str(S), "-q"])
    assert "changed: x" in r.output and "id clash" not in r.output, r.output
