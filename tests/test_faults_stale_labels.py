"""Issue 27, item 4: an acknowledged labeller edit that a kill -9 kept out of the label maps.
Every reader of a scan's labels (labels fuse, labels score, pack, report) refuses that scan alone,
in one line naming the replay command; `annotate --no-ui` replays it, and then the shards carry
the edit. Renders: the three synthetic scans at 64² (conftest.rendered64)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from hcdata import format as fmt
from hcdata.classes import CLASS_NAMES
from hcdata.cli import app

SID = "synth_000_000"
VIEW = "full_000"
HAIR = CLASS_NAMES.index("Hair")


@pytest.fixture
def R(rendered64, tmp_path) -> Path:
    out = tmp_path / "R"
    shutil.copytree(rendered64, out)
    return out


def _centre(scan: Path) -> tuple[int, int]:
    """A pixel well inside the person in VIEW (the middle of its alpha mask's rows and columns)."""
    a = fmt.read_png(scan / "alpha" / f"{VIEW}.png") > 0
    ys, xs = np.nonzero(a)
    return int(np.median(xs)), int(np.median(ys))


def _session_then_kill(scan: Path, fold: bool) -> tuple[int, int]:
    """A labelling session: the maps written once (a clean state), then a Hair stroke
    acknowledged (journal line fsynced, what the server does before its 200) and the process
    "killed": no close. ``fold``: the snapshot (prompts.json) took the edit, the maps did not."""
    from annotate.engines.classical import ClassicalEngine
    from annotate.session import Annotation

    ann = Annotation(scan, ClassicalEngine(), views=[VIEW, "full_009"])
    ann.flush(all_views=True)
    x, y = _centre(scan)
    assert fmt.read_png(fmt.label_path(scan, VIEW))[y, x] != HAIR
    ann.defer_prompt_save = True
    ann.stroke(VIEW, HAIR, 3, [[x - 2, y], [x + 2, y]], lift=False)
    ann.make_durable()
    if fold:
        ann.save_prompts()
        assert (scan / "annotation" / "prompts.journal").read_bytes() == b""
    del ann  # kill -9: no close, no label write
    return x, y


def _refusal(result, sid: str = SID) -> str:
    assert "Traceback" not in result.output, result.output
    lines = [ln for ln in result.output.splitlines() if "older than its edit journal" in ln]
    assert len(lines) == 1, result.output
    assert f"labels of {sid}" in lines[0] and f"--scan {sid} --no-ui" in lines[0], lines[0]
    return lines[0]


def _refusal_text(scan: Path) -> str:
    from hcdata.edits import stale_labels

    return stale_labels(scan)


@pytest.mark.parametrize("fold", [False, True], ids=["journal", "snapshot"])
def test_readers_refuse_stale_labels_then_a_replay_reaches_the_shards(R, tmp_path, fold):
    scan = R / SID
    x, y = _session_then_kill(scan, fold)
    run = CliRunner().invoke
    others = sorted(p.name for p in R.iterdir() if p.is_dir() and p.name != SID)

    r = run(app, ["labels", "fuse", str(R), "--max-pixels", "500"])
    _refusal(r)
    assert r.exit_code == 1
    for o in others:  # the other scans are fused
        assert (R / o / fmt.FUSED_LABELS_DIR / f"{VIEW}.png").is_file()
    assert not (scan / fmt.FUSED_LABELS_DIR).exists()

    r = run(app, ["labels", "score", str(R), "--labels", "labels", "--max-pixels", "500"])
    _refusal(r)
    assert r.exit_code == 1

    shards = tmp_path / "S"
    r = run(app, ["pack", str(R), "--out", str(shards), "-q"])
    _refusal(r)
    index = json.loads((shards / "index.json").read_text())
    assert SID not in index["scans"] and sorted(index["scans"]) == others

    r = run(app, ["report", str(R), "--out", str(tmp_path / "rep")])
    assert r.exit_code == 0 and "stale_labels 1" in r.output, r.output
    from hcdata.report.build import build_report

    rows = {row["id"]: row for row in build_report(R, tmp_path / "rep").rows}
    assert [why for f, why in rows[SID]["flags"] if f == "stale_labels"] == [_refusal_text(scan)]
    assert not any(f == "stale_labels" for o in others for f, _ in rows[o]["flags"])

    # the replay the line names; then the stroke is in the label map and in the shard
    r = run(app, ["annotate", "--renders", str(R), "--scan", SID, "--no-ui", "--classical"])
    assert r.exit_code == 0, r.output
    assert fmt.read_png(fmt.label_path(scan, VIEW))[y, x] == HAIR
    r = run(app, ["pack", str(R), "--out", str(shards), "-q"])
    assert r.exit_code == 0 and "older than" not in r.output, r.output
    index = json.loads((shards / "index.json").read_text())
    e = index["scans"][SID]
    with h5py.File(shards / e["shard"], "r") as f:
        g = f["scans"][SID]
        k = [str(v) for v in g.attrs["labelled_views"]].index(VIEW)
        assert g["labels"][k][y, x] == HAIR


def test_a_clean_close_and_an_auto_run_are_not_stale(R):
    """No false refusals: a session closed normally, and `annotate --auto` over a scan whose
    prompts.json holds edits (its pre-labels replace the maps on purpose)."""
    from annotate.engines.classical import ClassicalEngine
    from annotate.session import Annotation
    from hcdata.edits import stale_labels

    scan = R / SID
    ann = Annotation(scan, ClassicalEngine(), views=[VIEW])
    x, y = _centre(scan)
    ann.stroke(VIEW, HAIR, 3, [[x - 2, y], [x + 2, y]], lift=False)
    ann.close()
    assert stale_labels(scan) is None
    rec = json.loads((scan / "annotation" / "record.json").read_text())
    assert rec["labels_seq"] == json.loads((scan / "annotation" / "prompts.json").read_text())["journal_seq"] > 0
    r = CliRunner().invoke(app, ["annotate", "--renders", str(R), "--scan", SID, "--auto"])
    assert r.exit_code == 0, r.output
    assert stale_labels(scan) is None


def test_the_check_reads_only_the_files_the_format_names(tmp_path):
    """hcdata.edits against hand-written annotation files (docs/format.md): a non-empty journal,
    prompts.json ahead of record.json, and the legacy record without labels_seq."""
    from hcdata.edits import stale_labels

    scan = tmp_path / "R" / "s1"
    ann = scan / "annotation"
    ann.mkdir(parents=True)
    assert stale_labels(scan) is None  # never labelled
    (ann / "prompts.json").write_text('{"journal_seq": 7, "views": {}}')
    assert stale_labels(scan) is None  # no record: nothing says the maps are older
    (ann / "record.json").write_text('{"labels_seq": 7}')
    assert stale_labels(scan) is None
    (ann / "record.json").write_text('{"labels_seq": 6}')
    assert "holds edit 7, the label maps edit 6" in stale_labels(scan)
    (ann / "record.json").write_text('{"mode": "manual"}')  # written before labels_seq
    assert stale_labels(scan) is None
    (ann / "prompts.journal").write_bytes(b'{"seq": 8, "head": {}, "views": {}}\n')
    why = stale_labels(scan)
    assert why.startswith("labels of s1 are older than its edit journal") and "36 bytes" in why


def test_a_fusion_older_than_its_labels_is_refused_until_fused_again(R, tmp_path):
    """labels_fused/ derives from labels/: after a labelling session (closed cleanly) changed
    labels/, the old fused set lacks the edit; pack (which prefers it) and labels score refuse
    it, naming the fuse command, until `labels fuse` runs again."""
    import hashlib

    from annotate.engines.classical import ClassicalEngine
    from annotate.session import Annotation

    run = CliRunner().invoke
    scan = R / SID
    assert run(app, ["labels", "fuse", str(R), "--scan", SID, "--max-pixels", "300"]).exit_code == 0
    fusion = json.loads((scan / "annotation" / "fusion.json").read_text())
    assert fusion["input_sha256"] == {p.stem: hashlib.sha256(p.read_bytes()).hexdigest()
                                      for p in (scan / "labels").glob("*.png")}
    ann = Annotation(scan, ClassicalEngine(), views=[VIEW])
    x, y = _centre(scan)
    ann.stroke(VIEW, HAIR, 3, [[x - 2, y], [x + 2, y]], lift=False)
    ann.close()
    shards = tmp_path / "S"
    r = run(app, ["pack", str(R), "--out", str(shards), "-q"])
    (line,) = [ln for ln in r.output.splitlines() if SID in ln]
    assert f"labels_fused of {SID} is older than its labels/ (1 map(s) changed since the fusion: {VIEW})" in line
    assert f"hcdata labels fuse {R} --scan {SID}" in line
    assert SID not in json.loads((shards / "index.json").read_text())["scans"]
    r = run(app, ["labels", "score", str(R), "--scan", SID, "--labels", "labels_fused", "--max-pixels", "300"])
    assert r.exit_code == 1 and "older than its labels/" in r.output
    assert run(app, ["labels", "fuse", str(R), "--scan", SID, "--max-pixels", "300"]).exit_code == 0
    r = run(app, ["pack", str(R), "--out", str(shards), "-q"])
    assert "older than" not in r.output, r.output
    assert json.loads((shards / "index.json").read_text())["scans"][SID]["label_source"] == "fused"
