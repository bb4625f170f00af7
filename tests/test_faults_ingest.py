"""Issue 27 (ingest): bad input and faults. Each test reproduces one report on a small synthetic
capture (a synthetic human photographed by the project's renderer, tests/test_ingest.py) and
checks the one-line failure, what is left out and why, and that the rest of the run goes on."""
from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from hcdata.cli import app

CAMS = ("CC32871A000", "CC32871A001", "CC32871A002")


def _capture(path: Path, seed: int = 3, n_cameras: int = 3, **kw) -> Path:
    from hcdata.ingest.synthetic import write_capture

    write_capture(path, "multiview", n_cameras=n_cameras, photo_size=(160, 120), seed=seed, **kw)
    return path


def _ingest(root: Path, out: Path, *extra: str):
    return CliRunner().invoke(app, ["ingest", "multiview", str(root), "--out", str(out), "--size", "48", *extra])


def _meta(out: Path, entry: str) -> dict:
    return json.loads((out / entry / "meta.json").read_text())


def _left_out(meta: dict) -> dict:
    return {(x["camera"], x["tier"]): x["reason"] for x in meta["capture"]["views_left_out"]}


def _set_matrix(yml: Path, key: str, first: str) -> None:
    """Replace the first number of matrix ``key``'s data in an OpenCV YAML file by ``first``."""
    t = yml.read_text()
    i = t.index("data: [", t.index(f"{key}:")) + len("data: [")
    j = t.index(",", i)
    yml.write_text(t[:i] + f" {first}" + t[j:])


def _read_extri(cap: Path):
    fs = cv2.FileStorage(str(cap / "extri.yml"), cv2.FILE_STORAGE_READ)
    Rs = {c: fs.getNode(f"Rot_{c}").mat() for c in CAMS}
    Ts = {c: fs.getNode(f"T_{c}").mat() for c in CAMS}
    fs.release()
    return Rs, Ts


def _write_extri(cap: Path, Rs, Ts) -> None:
    """extri.yml with Rot_ and T_ only (no Rodrigues twin)."""
    fs = cv2.FileStorage(str(cap / "extri.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("names", list(CAMS))
    for c in CAMS:
        fs.write(f"Rot_{c}", Rs[c])
        fs.write(f"T_{c}", Ts[c])
    fs.release()


def _rename_camera(cap: Path, old: str, new: str) -> None:
    for f in ("intri.yml", "extri.yml"):
        t = (cap / f).read_text()
        t = t.replace(f"   - {old}\n", f'   - "{new}"\n').replace(f"_{old}:", f"_{new}:")
        (cap / f).write_text(t)


# ---------------------------------------------------------------- 1. markup in names, whole messages
def test_camera_named_markup_and_nan_K_fail_in_one_whole_line(tmp_path):
    """A camera named ``[/red]`` whose K holds a NaN: the run goes on to the next capture, the
    name and the matrix are printed verbatim (not eaten as markup), failures.json has the line."""
    root = tmp_path / "caps"
    a = _capture(root / "a")
    _capture(root / "b", seed=4)
    _rename_camera(a, CAMS[0], "[/red]")
    _set_matrix(a / "intri.yml", "K_[/red]", ".nan")
    res = _ingest(root, tmp_path / "r")
    assert res.exit_code == 0 and "Traceback" not in res.output, res.output
    assert "1 ingested, 0 already done, 1 failed" in res.output, res.output
    line = next(ln for ln in res.output.splitlines() if "FAILED" in ln)
    assert re.search(r"intri\.yml: camera \[/red\]: K is not a pinhole matrix \(\[\[nan, 0\.0, [0-9.]+\], "
                     r"\[0\.0, [0-9.]+, [0-9.]+\], \[0\.0, 0\.0, 1\.0\]\]\)", line), line
    fails = json.loads((tmp_path / "r" / "failures.json").read_text())
    assert [f["scan_id"] for f in fails] == ["a_000000"] and "camera [/red]: K is not" in fails[0]["reason"]
    assert (tmp_path / "r" / "b_000000" / "meta.json").is_file()


def test_nan_spelled_nan_in_intri_names_the_file_and_key(tmp_path):
    """``nan`` (OpenCV's YAML spells it ``.nan``) made OpenCV raise its own assertion, naming no file."""
    a = _capture(tmp_path / "caps" / "a")
    _set_matrix(a / "intri.yml", f"K_{CAMS[1]}", "nan")
    res = _ingest(a, tmp_path / "r")
    assert res.exit_code == 0 and "Traceback" not in res.output, res.output
    reason = json.loads((tmp_path / "r" / "failures.json").read_text())[0]["reason"]
    assert reason.startswith(f"{a / 'intri.yml'}: K_{CAMS[1]}: not a matrix of numbers"), reason
    assert "persistence" not in reason and "\n" not in reason, reason


def test_camera_name_that_yaml_reads_as_a_list_is_refused(tmp_path):
    """``- [/red]`` unquoted is a YAML list: it was turned into a 309-digit camera name."""
    a = _capture(tmp_path / "caps" / "a")
    t = (a / "intri.yml").read_text()
    (a / "intri.yml").write_text(t.replace(f"   - {CAMS[0]}\n", "   - [/red]\n"))
    res = _ingest(a, tmp_path / "r")
    reason = json.loads((tmp_path / "r" / "failures.json").read_text())[0]["reason"]
    assert reason == f"{a / 'intri.yml'}: names[0]: not a camera name (quote names that hold brackets)", reason
    assert res.exit_code == 0 and "Traceback" not in res.output


# ---------------------------------------------------------------- 2. one odd frame fails alone
def test_odd_frame_name_and_unreadable_capture_fail_alone(tmp_path):
    """A photo named ``².png`` (str.isdigit says yes, int says no) stopped the whole run as a
    bad option; a capture folder without images/ stopped every other capture. Each now fails
    alone, named, and the other captures are ingested."""
    root = tmp_path / "caps"
    a = _capture(root / "a")
    _capture(root / "b", seed=4)
    (root / "c").mkdir()
    (root / "c" / "intri.yml").write_bytes((a / "intri.yml").read_bytes())  # c: cameras, no images/
    odd = a / "images" / CAMS[0] / "².png"
    odd.write_bytes((a / "images" / CAMS[0] / "000000.png").read_bytes())
    res = _ingest(root, tmp_path / "r")
    assert res.exit_code == 0 and "Traceback" not in res.output and "Invalid value" not in res.output, res.output
    assert "2 ingested, 0 already done, 2 failed" in res.output, res.output
    fails = {f["scan_id"]: f["reason"] for f in json.loads((tmp_path / "r" / "failures.json").read_text())}
    assert set(fails) == {"a_²", "c"}, fails
    assert str(odd) in fails["a_²"] and "not a safe name" in fails["a_²"], fails
    assert fails["c"] == f"{root / 'c'}: no images/ folder", fails
    assert sorted(p.parent.name for p in (tmp_path / "r").glob("*/meta.json")) == ["a_000000", "b_000000"]
    # --frames selects by number; the odd stem has a position, never an int() of '²'
    res = _ingest(a, tmp_path / "r2", "--frames", "0")
    assert res.exit_code == 0 and "1 ingested" in res.output, res.output


def test_frame_number_is_ascii_digits_only():
    from hcdata.ingest.sources import frame_number

    assert frame_number("000075") == 75 and frame_number("²") is None and frame_number("٣") is None
    assert frame_number("frame_1") is None


# ---------------------------------------------------------------- 6. photo size against K
def _resize_photo(cap: Path, cam: str, size, mask_too: bool = True) -> None:
    for d in ("images", "masks") if mask_too else ("images",):
        p = cap / d / cam / "000000.png"
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(p), cv2.resize(img, size, interpolation=cv2.INTER_AREA))


def test_photo_of_another_size_than_its_K_is_left_out(tmp_path):
    """No W_/H_ in intri.yml: K is for the frame's majority size. A half-size photo gave a view
    with a person in alpha and no body pixels; a stretched one was accepted too. Both are now
    left out with the reason naming the photo; the other cameras stay."""
    a = _capture(tmp_path / "caps" / "a", n_cameras=4)  # two of 160×120: the most common size
    _resize_photo(a, CAMS[1], (80, 60))  # half size, same aspect
    _resize_photo(a, CAMS[2], (200, 120))  # stretched
    res = _ingest(a, tmp_path / "r")
    assert res.exit_code == 0, res.output
    meta = _meta(tmp_path / "r", "a_000000")
    out = _left_out(meta)
    assert out[(CAMS[1], "*")].startswith("000000.png: photo is 80×60, most photos of this frame are 160×120"), out
    assert out[(CAMS[2], "*")].startswith("000000.png: photo is 200×120, most photos"), out
    assert {c["name"].split("_", 1)[1] for c in meta["cameras"]} == {CAMS[0], "CC32871A003"}
    photo = a / "images" / CAMS[1] / "000000.png"
    assert f"warning a_000000: camera {CAMS[1]} left out: {photo}: photo is 80×60" in res.output, res.output
    assert len(meta["stats"]["warnings"]) == 2, meta["stats"]["warnings"]
    # with the size in the calibration, another aspect ratio leaves that camera out (it failed the entry)
    t = (a / "intri.yml").read_text()
    sizes = "".join(f"W_{c}: 160\nH_{c}: 120\n" for c in (*CAMS, "CC32871A003"))
    (a / "intri.yml").write_text(t.rstrip("\n") + "\n" + sizes)
    _resize_photo(a, CAMS[1], (160, 120))
    res = _ingest(a, tmp_path / "r2")
    assert res.exit_code == 0, res.output
    out = _left_out(_meta(tmp_path / "r2", "a_000000"))
    assert out[(CAMS[2], "*")] == (f"000000.png: photo is 200×120, camera {CAMS[2]} is calibrated for "
                                   "160×120 (another aspect ratio)"), out
    assert (CAMS[1], "*") not in out, out  # same aspect: K scaled to the photo (MVHumanNet's rule)


def test_principal_point_outside_the_photo_is_left_out():
    from hcdata.ingest.cameras import SourceCamera
    from hcdata.ingest.entry import photo_camera

    K = np.array([[150.0, 0, 80.0], [0, 150.0, 60.0], [0, 0, 1]])
    cam = SourceCamera("c", K, np.eye(4), 0, 0, np.zeros(0))
    ok, why = photo_camera(cam, 160, 120)
    assert ok is not None and why == "" and ok.width == 160
    none, why = photo_camera(cam, 80, 60)  # no majority to compare with: K's centre tells
    assert none is None and why.startswith("principal point (80.0, 60.0) lies outside the 80×60 photo"), why


def test_every_full_view_low_on_mask_is_flagged(tmp_path):
    """One camera's rotation off by 8° (a valid rotation, so the files pass): its full view has
    few body pixels inside the mask. The median of three views stayed high and nothing was
    flagged; now the view is listed, the entry is misaligned and the CLI warns."""
    a = _capture(tmp_path / "caps" / "a")
    Rs, Ts = _read_extri(a)
    turn = cv2.Rodrigues(np.array([[0.0], [np.radians(8.0)], [0.0]]))[0]  # about the camera's centre
    Rs[CAMS[1]], Ts[CAMS[1]] = turn @ Rs[CAMS[1]], turn @ Ts[CAMS[1]]
    _write_extri(a, Rs, Ts)
    res = _ingest(a, tmp_path / "r")
    assert res.exit_code == 0, res.output
    body = _meta(tmp_path / "r", "a_000000")["body"]
    share = body["body_on_mask"]["views"]
    assert body["body_on_mask"]["low"] == [f"full_{CAMS[1]}"], share
    assert share[f"full_{CAMS[1]}"] < 0.5 and body["body_on_mask"]["median"] > 0.85, share
    assert body["misaligned"] is True
    assert f"warning a_000000: views full_{CAMS[1]}: under 50% of the body's pixels" in res.output, res.output


# ---------------------------------------------------------------- smaller items
def test_missing_photo_of_one_camera_is_recorded(tmp_path):
    a = _capture(tmp_path / "caps" / "a")
    (a / "images" / CAMS[1] / "000000.png").unlink()
    res = _ingest(a, tmp_path / "r")
    assert res.exit_code == 0, res.output
    out = _left_out(_meta(tmp_path / "r", "a_000000"))
    assert out[(CAMS[1], "*")] == "no photo for this frame", out


def test_entry_is_claimed_before_the_finished_check(tmp_path, monkeypatch):
    """Two runs of one folder: the second run's early "finished?" look came before the first
    run published, so it ingested the entry again; and a run that met a held claim exited 0.
    The check is now repeated under the claim; an entry held elsewhere waits for the end of the
    run, is then waited for, and if still held is "busy": exit 1, not a failure of the input."""
    import hcdata.ingest.run as run_mod
    from hcdata.ingest import IngestOptions, discover, ingest_all
    from hcdata.render.guard import scan_claim

    a = _capture(tmp_path / "caps" / "a")
    out = tmp_path / "r"
    assert [r.status for r in ingest_all(discover(a, "multiview"), out, IngestOptions(size=48))] == ["rendered"]
    meta = out / "a_000000" / "meta.json"
    before = (meta.stat().st_ino, meta.stat().st_mtime_ns)
    monkeypatch.setattr(run_mod, "is_done", lambda *a: False)  # the early look saw it unfinished
    res = ingest_all(discover(a, "multiview"), out, IngestOptions(size=48))
    assert [(r.status, r.reason) for r in res] == [("skipped", "already ingested (by another run)")]
    assert (meta.stat().st_ino, meta.stat().st_mtime_ns) == before  # not ingested twice
    monkeypatch.undo()
    monkeypatch.setattr(run_mod, "BUSY_WAIT_S", 0.5)
    with scan_claim(out, "a_000000"):  # another run holds the entry all along
        res = _ingest(a, out, "--force")
    assert res.exit_code == 1, res.output
    assert "BUSY a_000000: another process is ingesting this entry (waited 0.5 s)" in res.output, res.output
    assert "0 ingested, 0 already done, 0 failed, 1 busy" in res.output, res.output
    assert not (out / "failures.json").exists() or json.loads((out / "failures.json").read_text()) == []
    assert (meta.stat().st_ino, meta.stat().st_mtime_ns) == before


def test_entry_held_elsewhere_is_taken_up_when_released(tmp_path, monkeypatch):
    """The other run lets go of an entry without finishing it (failed, killed): this run, coming
    back to it after its other entries, ingests it, each entry once."""
    import contextlib

    import hcdata.ingest.run as run_mod
    from hcdata.ingest import IngestOptions, discover, ingest_all
    from hcdata.render.guard import scan_claim

    a = _capture(tmp_path / "caps" / "a", n_frames=2)
    out = tmp_path / "r"
    monkeypatch.setattr(run_mod, "BUSY_WAIT_S", 60.0)
    held = contextlib.ExitStack()
    held.enter_context(scan_claim(out, "a_000000"))
    seen = []

    def on_result(r, done, total):
        seen.append((r.scan_id, r.status, done, total))
        if r.scan_id == "a_000001":
            held.close()  # the other run gives up a_000000 once this run has done the rest

    res = ingest_all(discover(a, "multiview"), out, IngestOptions(size=48), on_result=on_result)
    assert seen == [("a_000001", "rendered", 1, 2), ("a_000000", "rendered", 2, 2)], seen
    assert sorted(r.status for r in res) == ["rendered", "rendered"] and (out / "a_000000" / "meta.json").is_file()


# ---------------------------------------------------------------- what held: keep it held
@pytest.mark.parametrize("damage", ["binary", "det_minus_one", "scaled", "dotdot_name", "zero_photo"])
def test_held_bad_files_fail_in_one_line(tmp_path, damage):
    a = _capture(tmp_path / "caps" / "a")
    if damage == "binary":
        (a / "extri.yml").write_bytes(bytes(range(256)) * 4)
    elif damage in ("det_minus_one", "scaled"):
        Rs, Ts = _read_extri(a)
        Rs[CAMS[0]] = Rs[CAMS[0]] @ np.diag([1.0, 1.0, -1.0]) if damage == "det_minus_one" else 1.1 * Rs[CAMS[0]]
        _write_extri(a, Rs, Ts)
    elif damage == "dotdot_name":
        _rename_camera(a, CAMS[0], "../../x")
    else:
        (a / "images" / CAMS[0] / "000000.png").write_bytes(b"")
    res = _ingest(a, tmp_path / "r")
    assert res.exit_code == 0 and "Traceback" not in res.output, res.output
    if damage == "dotdot_name":  # no photo folder can be named so: that camera has no photo
        out = _left_out(_meta(tmp_path / "r", "a_000000"))
        assert out[("../../x", "*")] == "no photo for this frame" and out[(CAMS[0], "*")] == \
            "no calibration for this camera", out
        assert not (tmp_path / "x").exists()
        return
    reason = json.loads((tmp_path / "r" / "failures.json").read_text())[0]["reason"]
    want = {"binary": f"{a / 'extri.yml'}: not an OpenCV FileStorage YAML",
            "det_minus_one": f"{a / 'extri.yml'}: camera {CAMS[0]}: rotation is not orthonormal with det +1",
            "scaled": f"{a / 'extri.yml'}: camera {CAMS[0]}: rotation is not orthonormal with det +1",
            "zero_photo": f"{a / 'images' / CAMS[0] / '000000.png'}: missing or unreadable image"}[damage]
    assert reason.startswith(want) and "\n" not in reason, reason


def test_held_what_a_killed_run_leaves_is_cleaned_up(tmp_path):
    """kill -9 mid-run leaves a temp folder and a lock file nobody holds: the next run ingests
    the entry, removes both, and publishes nothing half-written."""
    a = _capture(tmp_path / "caps" / "a")
    out = tmp_path / "r"
    (out / ".tmp-a_000000-4242" / "rgb").mkdir(parents=True)
    (out / ".tmp-a_000000-4242" / "rgb" / "full_x.png").write_bytes(b"half")
    (out / ".lock-a_000000").write_text("")
    (out / ".tmp-a_000000x-4242").mkdir()  # another entry's temp (a longer id): not touched
    res = _ingest(a, out)
    assert res.exit_code == 0 and "1 ingested" in res.output, res.output
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == [".tmp-a_000000x-4242"]
    assert (out / "a_000000" / "meta.json").is_file()
