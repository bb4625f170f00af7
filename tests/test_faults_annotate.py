"""Issue 21, reproductions 9 and 11 (labeller): an acknowledged edit survives kill -9 (the
8-thread kill test), bad numbers and non-booleans are 400s, writes stay in the scan folder."""
from __future__ import annotations

import http.client
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
import _annot_fixtures as F  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent

# A server on the toy scan with the classical engine (strokes need no model), in its own process
# so that it can be killed; SLOW_SAVE makes every prompts.json save take 0.5 s (a slow disk).
_SERVER = textwrap.dedent("""
    import os, sys, time
    sys.path.insert(0, sys.argv[2])
    from pathlib import Path
    from annotate.engines.classical import ClassicalEngine
    from annotate.web.server import serve_background
    from annotate.session import Annotation
    if os.environ.get("SLOW_SAVE"):
        real = Annotation.save_prompts
        def slow(self):
            time.sleep(0.5)
            real(self)
        Annotation.save_prompts = slow
    ann = Annotation(Path(sys.argv[1]), ClassicalEngine())
    srv, _t = serve_background(ann, 0, encode=False)
    print(srv.server_address[1], flush=True)
    while True:
        time.sleep(1)
""")


def _start(scan: Path, slow: bool = False):
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    if slow:
        env["SLOW_SAVE"] = "1"
    p = subprocess.Popen([sys.executable, "-c", _SERVER, str(scan), str(TESTS)], env=env,
                         stdout=subprocess.PIPE, text=True)
    port = int(p.stdout.readline())
    return p, port


def _post(conn, port, path, body):
    conn.request("POST", path, body=json.dumps(body),
                 headers={"Host": f"127.0.0.1:{port}", "Content-Type": "application/json"})
    r = conn.getresponse()
    return r.status, json.loads(r.read() or b"{}")


def _stroke(k: int) -> dict:
    y = 20 + (k % 50)
    return {"class": 3, "radius": 2, "points": [[30, y], [40, y]]}


def _ids_on_disk(scan: Path) -> set[str]:
    """Stroke ids in prompts.json after a restart (a session opening the scan replays the journal)."""
    from annotate.engines.classical import ClassicalEngine
    from annotate.session import Annotation

    ann = Annotation(scan, ClassicalEngine(), autosave=False)
    on_disk = json.loads((scan / "annotation" / "prompts.json").read_text())
    ids = {s["id"] for vs in on_disk["views"].values() for s in vs["strokes"]}
    assert ids == {s["id"] for vs in ann.state["views"].values() for s in vs["strokes"]}
    return ids


def test_a_stroke_answered_200_survives_kill_9(tmp_path):
    """Stroke, 200, kill -9 at once (a slow disk: each prompts.json save takes 0.5 s): the
    stroke is there after the restart. On main the save came after the reply: lost 5 of 5."""
    scan = F.make_toy_scan(tmp_path / "renders")
    p, port = _start(scan, slow=True)
    try:
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        status, st = _post(conn, port, "/api/scan/toy/view/full_000/stroke", _stroke(0))
        assert status == 200
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(30)
    assert st["id"] in _ids_on_disk(scan)


def test_8_threads_kill_9_loses_no_acknowledged_edit(tmp_path):
    """8 client threads stroke as fast as they can; kill -9 mid-load; every stroke that was
    answered 200 is in prompts.json after the restart (bounded: ~1.5 s of load, loopback)."""
    scan = F.make_toy_scan(tmp_path / "renders")
    p, port = _start(scan)
    acked: list[str] = []
    stop = threading.Event()

    def client(t: int):
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        k = 0
        while not stop.is_set():
            try:
                status, st = _post(conn, port, f"/api/scan/toy/view/full_{90 * (t % 4):03d}/stroke",
                                   _stroke(t * 1000 + k))
            except (OSError, http.client.HTTPException, ValueError):
                return  # the server is gone
            if status == 200:
                acked.append(st["id"])
            k += 1

    threads = [threading.Thread(target=client, args=(t,)) for t in range(8)]
    for t in threads:
        t.start()
    try:
        t0 = time.monotonic()
        while len(acked) < 150 and time.monotonic() - t0 < 20:
            time.sleep(0.05)
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(30)
        stop.set()
        for t in threads:
            t.join(30)
    assert len(acked) >= 100
    missing = set(acked) - _ids_on_disk(scan)
    print(f"8-thread kill test: {len(acked)} strokes acknowledged, {len(missing)} lost")
    assert not missing, f"{len(missing)} of {len(acked)} acknowledged strokes lost"


# ---------------------------------------------------------------- 11. bad numbers, symlinks
@pytest.fixture
def served(tmp_path):
    from annotate.engines.classical import ClassicalEngine
    from annotate.web.server import serve_background
    from annotate.session import Annotation

    scan = F.make_toy_scan(tmp_path / "renders")
    ann = Annotation(scan, ClassicalEngine())
    srv, _t = serve_background(ann, 0, encode=False)
    yield srv, ann
    srv.shutdown()
    srv.server_close()
    ann.close()


def _raw(port, path, text: str):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    conn.request("POST", path, body=text.encode(),
                 headers={"Host": f"127.0.0.1:{port}", "Content-Type": "application/json"})
    r = conn.getresponse()
    return r.status, r.read()


@pytest.mark.parametrize("action, text", [
    ("preview", '{"x": 40, "y": 40, "class": 3, "object": 1e309}'),
    ("click", '{"x": 40, "y": 40, "class": 3, "object": 1e309}'),
    ("cycle", '{"class": 3, "step": 1e309}'),
    ("cycle", '{"class": 3, "step": 1e12}'),
    ("preview", '{"x": 40, "y": 40, "class": 3, "object": -5}'),
    ("preview", '{"x": 40, "y": 40, "class": 3, "object": 2.5}'),
    ("click", '{"x": 40, "y": 40, "class": 3, "positive": "false"}'),
    ("click", '{"x": 40, "y": 40, "class": 3, "propagate": 0}'),
    ("stroke", '{"class": 3, "radius": 2, "points": [[30, 30], [31, 30]], "lift": "no"}'),
    ("done", '{"done": "false"}'),
    ("done", '{"done": null}'),
    ("click", "[" * 100000 + "]" * 100000),
    ("click", '{"a":' * 50000 + "1" + "}" * 50000),
])
def test_out_of_range_numbers_and_non_booleans_are_400(served, action, text):
    srv, ann = served
    port = srv.server_address[1]
    status, body = _raw(port, f"/api/scan/toy/view/full_000/{action}", text)
    assert status == 400, (status, body[:200])
    assert json.loads(body)["error"]
    assert not ann.state["views"]["full_000"]["done"]
    assert ann.state["views"]["full_000"]["points"] == []
    # and the server keeps serving
    status, _ = _raw(port, "/api/scan/toy/view/full_000/done", '{"done": true}')
    assert status == 200 and ann.state["views"]["full_000"]["done"]


def test_writes_do_not_follow_a_symlinked_annotation_folder(tmp_path):
    from annotate.engines.classical import ClassicalEngine
    from annotate.session import Annotation, AnnotationError

    scan = F.make_toy_scan(tmp_path / "renders")
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (scan / "annotation").symlink_to(outside)
    with pytest.raises(AnnotationError, match="a symlink out of .*refusing to write there"):
        Annotation(scan, ClassicalEngine())
    assert list(outside.iterdir()) == []


def test_the_journal_stays_short_and_replays_what_prompts_json_lacks(tmp_path):
    """In-process: every acknowledged edit is a journal line until prompts.json holds it; a
    snapshot drops the lines it holds; a restart folds the rest in (and a torn last line, never
    acknowledged, is dropped)."""
    from annotate.engines.classical import ClassicalEngine
    from annotate.session import Annotation

    scan = F.make_toy_scan(tmp_path / "renders")
    ann = Annotation(scan, ClassicalEngine())
    ann.defer_prompt_save = True  # as under the server: the snapshot comes later
    ids = []
    for k in range(5):
        ids.append(ann.stroke("full_000", 3, 2, [[30, 20 + k], [40, 20 + k]], lift=False))
        ann.make_durable()
    journal = scan / "annotation" / "prompts.journal"
    assert len(journal.read_bytes().splitlines()) == 5
    ann.save_prompts()
    assert journal.read_bytes() == b""
    ids.append(ann.stroke("full_090", 3, 2, [[30, 30], [40, 30]], lift=False))
    ann.make_durable()
    with open(journal, "ab") as f:
        f.write(b'{"seq": 999, "head": {}, "views": {"full_000": ')  # a torn, unanswered write
    del ann  # "killed": no close, no final save
    ann2 = Annotation(scan, ClassicalEngine(), autosave=False)
    got = [s["id"] for vs in ann2.state["views"].values() for s in vs["strokes"]]
    assert sorted(got) == sorted(ids)
    assert journal.read_bytes() == b""
    assert ann2.stroke("full_000", 3, 2, [[30, 40], [40, 40]], lift=False) not in ids  # ids go on after a replay


def test_a_snapshot_under_a_stream_of_edits_keeps_only_the_newer_lines(tmp_path):
    from annotate.engines.classical import ClassicalEngine
    from annotate.state.persistence import replay_journal
    from annotate.session import Annotation

    scan = F.make_toy_scan(tmp_path / "renders")
    ann = Annotation(scan, ClassicalEngine())
    ann.defer_prompt_save = True
    seqs = []
    for k in range(4):
        ann.stroke("full_000", 3, 2, [[30, 20 + k], [40, 20 + k]])
        ann.make_durable()
        seqs.append(ann._edit_seq)
    with ann._journal_lock:
        ann._trim_journal(seqs[1])  # a snapshot that holds the first two edits; two came after
    lines = [json.loads(ln) for ln in (scan / "annotation" / "prompts.journal").read_bytes().splitlines()]
    assert [ln["seq"] for ln in lines] == seqs[2:]
    ann.stroke("full_000", 3, 2, [[30, 50], [40, 50]])
    ann.make_durable()  # appends to the rewritten journal
    assert len((scan / "annotation" / "prompts.journal").read_bytes().splitlines()) == 3
    assert replay_journal(ann.prompts_path) == 3
