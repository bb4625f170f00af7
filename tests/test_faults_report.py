"""Issue 21, reproductions 6-8 and 11 (report, exclusion list): one bad meta.json is a flagged row,
camera names never become paths unchecked, no reason can inject an exclusion, every renders
folder owns its list. Renders: three synthetic scans at 64² (conftest.rendered64)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from hcdata import format as fmt
from hcdata.cli import app

BAD = "synth_000_001"


@pytest.fixture
def R(rendered64, tmp_path) -> Path:
    out = tmp_path / "data" / "R"
    shutil.copytree(rendered64, out)
    return out


def _edit_meta(scan: Path, fn) -> None:
    meta = json.loads((scan / fmt.META_FILE).read_text())
    fn(meta)
    (scan / fmt.META_FILE).write_text(json.dumps(meta))


def _report(R: Path, out: Path, *extra: str):
    res = CliRunner().invoke(app, ["report", str(R), "--out", str(out), "-j", "1", *extra])
    assert "Traceback" not in res.output, res.output
    return res


def _rows(out: Path) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text())["row"] for p in (out / "cache").glob("*.json")}


# ---------------------------------------------------------------- 6. one bad meta.json
def test_bad_stats_fields_are_problems_on_their_row_not_the_end_of_the_report(R, tmp_path):
    """On main: stats.n_faces = "x" ended the report (exit 2, "Cannot specify ',' with 's'."),
    [1, 2] with a TypeError."""
    def bad(m):
        m["stats"].update(n_faces="x", n_vertices=[1, 2], textured="yes")

    _edit_meta(R / BAD, bad)
    _edit_meta(R / "synth_000_002", lambda m: m["stats"].update(n_faces={"a": 1}, n_vertices=10**30))
    res = _report(R, tmp_path / "rep")
    assert res.exit_code == 0, res.output
    rows = _rows(tmp_path / "rep")
    for sid, fields in ((BAD, ("n_faces", "n_vertices", "textured")), ("synth_000_002", ("n_faces", "n_vertices"))):
        assert rows[sid]["status"] == "rendered"
        for f in fields:
            assert rows[sid][f] is None
            assert any(f"meta.json: stats.{f}" in p for p in rows[sid]["problems"]), rows[sid]["problems"]
    assert rows["synth_000_000"]["status"] == "rendered" and rows["synth_000_000"]["n_faces"] > 0
    assert "synth_000_002" in (tmp_path / "rep" / "index.html").read_text()


@pytest.mark.parametrize("how", [("deep nesting", "K strings"), ("deep field", "width text"), ("list", "no cameras")])
def test_a_broken_meta_json_is_a_failed_row_naming_the_file(R, tmp_path, how):
    for sid, h in zip((BAD, "synth_000_002"), how):
        p = R / sid / fmt.META_FILE
        if h == "deep nesting":
            p.write_text("[" * 100000 + "]" * 100000)
        elif h == "deep field":
            text = p.read_text()
            p.write_text(text[:-1].rstrip().rstrip("}") + ', "deep": ' + "[" * 100000 + "]" * 100000 + "}")
        elif h == "list":
            p.write_text("[1, 2]")
        elif h == "K strings":
            _edit_meta(R / sid, lambda m: m["cameras"][3].__setitem__("K", [["a"] * 3] * 3))
        elif h == "width text":
            _edit_meta(R / sid, lambda m: m["cameras"][0].__setitem__("width", "64"))
        elif h == "no cameras":
            _edit_meta(R / sid, lambda m: m.__setitem__("cameras", {"a": 1}))
    res = _report(R, tmp_path / "rep")
    assert res.exit_code == 0, res.output
    rows = _rows(tmp_path / "rep")
    for sid in (BAD, "synth_000_002"):
        assert rows[sid]["status"] == "invalid"
        assert str(R / sid / fmt.META_FILE) in rows[sid]["failure"] and "\n" not in rows[sid]["failure"]
    assert rows["synth_000_000"]["status"] == "rendered"


# ---------------------------------------------------------------- 7. camera names as paths
def test_an_unsafe_camera_name_never_becomes_a_path(R, tmp_path):
    sid = "synth_000_002"
    shutil.rmtree(R / sid / "labels")
    _edit_meta(R / sid, lambda m: m["cameras"][0].__setitem__("name", "../../../secret"))
    res = _report(R, tmp_path / "rep")
    assert res.exit_code == 0, res.output
    row = _rows(tmp_path / "rep")[sid]
    assert row["status"] == "invalid" and "unsafe camera name '../../../secret'" in row["failure"]
    assert not list(tmp_path.rglob("secret*"))


# ---------------------------------------------------------------- 8. exclusion-list injection
SEPARATORS = ["\r", "\u2028", "\n", "\x85", "\x1c", "\u2029", "\v", "\f", " # ", "\r\n"]


def test_no_reason_can_inject_an_exclusion(R, tmp_path):
    """A failures.json reason holding any line separator (or '#') cannot list another scan or
    break the list: on main "\\r" excluded synth_000_002 and U+2028 made the list unreadable."""
    from hcdata.shards import read_index
    from hcdata.shards.pack import pack, read_exclude_list

    reasons = {f"broken_{k:02d}": f"mesh broken{sep}synth_000_002 injected" for k, sep in enumerate(SEPARATORS)}
    (R / "failures.json").write_text(json.dumps([{"scan_id": sid, "source": "x", "reason": why}
                                                 for sid, why in reasons.items()]))
    excl = tmp_path / "exclude.txt"  # named, so that the test is the same on main
    res = _report(R, tmp_path / "rep", "--exclude-flagged", "failed", "--exclude", str(excl))
    assert res.exit_code == 0, res.output
    listed = read_exclude_list(excl)
    assert listed == {sid: f"failed: {why}" for sid, why in reasons.items()}
    res = _report(R, tmp_path / "rep", "--exclude", str(excl))  # the report reads its own list back
    assert res.exit_code == 0, res.output
    pack(R, tmp_path / "P", passes=["rgb"], progress=False, exclude=excl)
    assert "synth_000_002" in read_index(tmp_path / "P")["scans"]
    assert sorted(read_index(tmp_path / "P")["excluded"]["scans"]) == sorted(reasons)


def test_a_hand_written_line_with_a_carriage_return_stays_one_line(R, tmp_path):
    from hcdata.shards.pack import read_exclude_list

    (R / "exclude.txt").write_bytes("synth_000_000 mesh broken\rsynth_000_002 injected\u2028x\r\n"
                                    "synth_000_001 by hand  # comment\r\n".encode())
    assert read_exclude_list(R / "exclude.txt") == {
        "synth_000_000": "mesh broken\rsynth_000_002 injected\u2028x", "synth_000_001": "by hand"}


# ---------------------------------------------------------------- 11. the list's file and place
def test_a_non_utf8_exclusion_list_is_one_line_naming_the_file(R, tmp_path):
    from hcdata.shards.pack import pack

    excl = tmp_path / "exclude.txt"
    excl.write_bytes(b"synth_000_000 caf\xe9\n")
    res = _report(R, tmp_path / "rep", "--exclude", str(excl))
    assert res.exit_code == 2
    err = [ln for ln in res.output.splitlines() if "error" in ln]
    assert len(err) == 1 and str(excl) in err[0] and "not UTF-8" in err[0], res.output
    with pytest.raises(ValueError, match=r"exclude\.txt: not UTF-8 text"):
        pack(R, tmp_path / "P", passes=["rgb"], progress=False, exclude=excl)
    shutil.copy(excl, R / "exclude.txt")  # the default place too
    with pytest.raises(ValueError, match=r"exclude\.txt: not UTF-8 text"):
        pack(R, tmp_path / "P", passes=["rgb"], progress=False)


def test_two_renders_folders_in_one_parent_keep_their_own_lists(R, tmp_path):
    from hcdata.shards import read_index
    from hcdata.shards.pack import pack

    B = R.parent / "B"
    shutil.copytree(R, B)
    shutil.rmtree(R / BAD / "labels")  # unlabelled in R only
    res = _report(R, tmp_path / "rep", "--exclude-flagged", "unlabelled")
    assert res.exit_code == 0, res.output
    assert (R / "exclude.txt").is_file() and not (R.parent / "curation").exists()
    pack(B, tmp_path / "PB", passes=["rgb"], progress=False)
    assert BAD in read_index(tmp_path / "PB")["scans"]
    pack(R, tmp_path / "PR", passes=["rgb"], progress=False)
    assert BAD not in read_index(tmp_path / "PR")["scans"]


def test_concurrent_reports_into_one_folder_take_turns(R, tmp_path):
    """The report folder has the publish lock too: a second writer waits (or says busy)."""
    from hcdata import publish
    from hcdata.report.build import build_report

    out = tmp_path / "rep"
    out.mkdir()
    import threading

    def second():
        try:
            with publish.scan_lock(out, "report", timeout=0):
                got.append("locked")
        except publish.BusyError as e:
            got.append(e)

    got = []
    with publish.scan_lock(out, "test"):
        t = threading.Thread(target=second)
        t.start()
        t.join(30)
    assert isinstance(got[0], publish.BusyError) and "busy" in str(got[0])
    assert build_report(R, out, workers=1).page.is_file()


def test_pack_refuses_an_unsafe_camera_name_in_one_line(R, tmp_path):
    from hcdata.shards import read_index
    from hcdata.shards.pack import pack

    _edit_meta(R / BAD, lambda m: m["cameras"][0].__setitem__("name", "../../../secret"))
    rep = pack(R, tmp_path / "P", passes=["rgb"], progress=False)
    why = dict(rep.invalid)[BAD]
    assert "unsafe camera name '../../../secret'" in why and "\n" not in why
    assert BAD not in read_index(tmp_path / "P")["scans"]
