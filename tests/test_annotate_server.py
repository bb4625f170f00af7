"""The annotation server over real HTTP: actions, autosave/resume, headless CLI, security."""
from __future__ import annotations

import base64
import http.client
import json
import os
import socket
import sys
import threading
import zlib
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import _annot_fixtures as F  # noqa: E402

from annotate.engines import OnnxSamEngine  # noqa: E402
from annotate.web.server import make_server, serve_background  # noqa: E402
from annotate.session import Annotation  # noqa: E402
from hcdata import format as fmt  # noqa: E402
from hcdata.classes import CLASS_ID  # noqa: E402


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return F.export_tiny_sam(tmp_path_factory.mktemp("m"))


@pytest.fixture()
def served(tmp_path, models):
    scan = F.make_toy_scan(tmp_path / "renders")
    ann = Annotation(scan, OnnxSamEngine(*models))
    srv, _t = serve_background(ann, 0)
    yield srv, ann, scan
    srv.shutdown()
    srv.server_close()
    ann.close()


class Client:
    def __init__(self, srv):
        self.port = srv.server_address[1]
        self.conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=30)

    def raw(self, method, path, body=None, headers=None):
        h = {"Host": f"127.0.0.1:{self.port}"}
        if body is not None:
            h["Content-Type"] = "application/json"
            body = json.dumps(body)
        h.update(headers or {})
        self.conn.request(method, path, body=body, headers=h)
        r = self.conn.getresponse()
        data = r.read()
        if r.getheader("Connection", "").lower() == "close":
            self.conn.close()
            self.conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=30)
        return r.status, data

    def json(self, method, path, body=None):
        status, data = self.raw(method, path, body)
        assert status == 200, (path, status, data[:300])
        return json.loads(data)


def labels_of(st):
    raw = zlib.decompress(base64.b64decode(st["labels"]))
    return np.frombuffer(raw, np.uint8).reshape(st["height"], st["width"])


def test_server_binds_loopback_only(served):
    srv, _ann, _scan = served
    assert srv.server_address[0] == "127.0.0.1"
    # Not reachable on another address of this machine (when it has one).
    try:
        ip = socket.gethostbyname(socket.gethostname())
    except OSError:
        ip = "127.0.0.1"
    if not ip.startswith("127."):
        with pytest.raises(OSError):
            socket.create_connection((ip, srv.server_address[1]), timeout=2).close()


def test_actions_over_http(served):
    srv, ann, scan = served
    c = Client(srv)
    info = c.json("GET", "/api/scan/toy/session")
    assert info["engine"]["family"] == "sam" and len(info["classes"]) == 28
    assert [v["name"] for v in info["views"]] == ann.views
    status, png = c.raw("GET", "/api/scan/toy/view/full_000/image.png")
    assert status == 200 and png[:4] == b"\x89PNG"
    st0 = c.json("GET", "/api/scan/toy/view/full_000/state")
    prior = labels_of(st0)
    # Positive click: the tiny decoder's disc (48 px in the 1024 frame, 4.5 px here) appears.
    st = c.json("POST", "/api/scan/toy/view/full_000/click",
                {"x": 48.5, "y": 60.5, "positive": True, "class": CLASS_ID["Upper_Clothing"]})
    lab = labels_of(st)
    disc = F.expected_disc(96, 96, 48.5, 60.5, F.RADII[2])
    assert (lab[disc] == CLASS_ID["Upper_Clothing"]).mean() > 0.9
    assert st["objects"] == [{"key": "22:0", "class": 22, "choice": 2, "n": 4}]
    # Cycle to the next candidate (radius 72) and back via undo.
    st = c.json("POST", "/api/scan/toy/view/full_000/cycle", {"class": 22})
    assert st["choice"] == 3 and (labels_of(st) == 22).sum() > (lab == 22).sum()
    st = c.json("POST", "/api/scan/toy/undo", {"view": "full_000"})
    np.testing.assert_array_equal(labels_of(st), lab)
    st = c.json("POST", "/api/scan/toy/undo", {"view": "full_000"})
    np.testing.assert_array_equal(labels_of(st), prior)
    st = c.json("POST", "/api/scan/toy/redo", {"view": "full_000"})
    np.testing.assert_array_equal(labels_of(st), lab)
    # Negative click of the same class cuts a hole.
    st = c.json("POST", "/api/scan/toy/view/full_000/click",
                {"x": 48.5, "y": 60.5, "positive": False, "class": 22})
    assert labels_of(st)[60, 48] != 22
    pid = st["id"]
    st = c.json("POST", "/api/scan/toy/view/full_000/delete", {"id": pid})
    np.testing.assert_array_equal(labels_of(st), lab)
    # Brush and done.
    st = c.json("POST", "/api/scan/toy/view/full_090/stroke",
                {"class": CLASS_ID["Hair"], "radius": 2, "points": [[40, 30], [44, 30]]})
    assert labels_of(st)[29, 42] == CLASS_ID["Hair"]
    st = c.json("POST", "/api/scan/toy/view/full_090/done", {"done": True})
    assert st["done"] and st["views"]["full_090"]["done"]
    # Save: every label map on disk equals what the server shows.
    out = c.json("POST", "/api/scan/toy/save", {})
    assert sorted(out["written"]) == sorted(f"labels/{v}.png" for v in ann.views)
    for v in ann.views:
        on_disk = fmt.read_png(fmt.label_path(scan, v))
        np.testing.assert_array_equal(on_disk, labels_of(c.json("GET", f"/api/scan/toy/view/{v}/state")))
    rec = json.loads((scan / "annotation" / "record.json").read_text())
    assert rec["engine"]["decoder"]["sha256"] and rec["n_clicks"] == 2 and rec["done"] == ["full_090"]
    assert "active_s" in rec
    # Bad bodies are 4xx with a message, and the server keeps serving.
    assert c.raw("POST", "/api/scan/toy/view/full_000/click", {"x": 1})[0] == 400
    assert c.raw("POST", "/api/scan/toy/view/full_000/click",
                 {"x": 500, "y": 1, "class": 2})[0] == 400
    assert c.raw("POST", "/api/scan/toy/view/full_000/cycle", {"class": "Tongue"})[0] == 400
    assert c.json("GET", "/api/scans") == {"scans": ["toy"]}


def test_autosave_and_resume(served, models):
    srv, ann, scan = served
    c = Client(srv)
    # No polling: every write of the session notifies, and the test waits for the write that
    # holds the click (timeout = a hang, not a tuning knob).
    wrote = threading.Condition()

    def notifying(method):
        def call(*a, **k):
            out = method(*a, **k)
            with wrote:
                wrote.notify_all()
            return out
        return call

    ann.save_prompts, ann.write_labels = notifying(ann.save_prompts), notifying(ann.write_labels)
    pf = scan / "annotation" / "prompts.json"
    p = fmt.label_path(scan, "full_000")
    try:
        st = c.json("POST", "/api/scan/toy/view/full_000/click",
                    {"x": 30.5, "y": 50.5, "positive": True, "class": "Apparel", "propagate": False})
        # prompts.json is written right after the reply; the label map by the background writer.
        with wrote:
            assert wrote.wait_for(lambda: pf.is_file() and json.loads(pf.read_text())["views"]["full_000"]["points"],
                                  timeout=30)
            assert wrote.wait_for(lambda: p.is_file() and (fmt.read_png(p) == labels_of(st)).all(), timeout=30)
    finally:
        del ann.save_prompts, ann.write_labels
    saved = json.loads(pf.read_text())
    assert saved["views"]["full_000"]["points"][0]["class"] == CLASS_ID["Apparel"]
    np.testing.assert_array_equal(fmt.read_png(p), labels_of(st))
    # A new session (crash, closed tab, restart) resumes the same prompts and labels.
    again = Annotation(scan, OnnxSamEngine(*models), autosave=False)
    assert again.state["views"] == ann.state["views"]
    np.testing.assert_array_equal(again.labels("full_000"), labels_of(st))
    assert again.engine.encode_calls == 0 and again.cache.hits["disk"] == 1  # embedding cache


@pytest.mark.parametrize("path", [
    "/api/scan/../session", "/api/scan/%2e%2e/session", "/api/scan/toy/view/..%2F..%2Fmeta/state",
    "/api/scan/toy/view/%2Fetc%2Fpasswd/image.png", "/api/scan/toy/view/../../meta.json/state",
    "/static/../server.py", "/static/%2e%2e/server.py", "/static/..%2fserver.py",
    "/api/scan/other/session", "//etc/passwd", "/api/scan/toy/view/full_999/state",
    "/api/scan/toy/view/.hidden/state", "/api/scan/toy/view/full_000/../../../x",
    "/static/server.py", "/static/", "/api/scan/%2Ftmp/session", "/etc/passwd",
    "/api/scan/toy/view/full_000%00/state", "/api/scan/toy/view/full_000\\..\\x/state",
])
def test_escaping_paths_are_4xx(served, path):
    srv, _ann, _scan = served
    status, _ = Client(srv).raw("GET", path)
    assert 400 <= status < 500, (path, status)


def test_nothing_outside_the_scan_is_written_and_host_checked(served, tmp_path):
    srv, _ann, scan = served
    c = Client(srv)
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")}
    assert c.raw("GET", "/api/scan/toy/session", headers={"Host": "evil.example:80"})[0] == 403
    assert c.raw("POST", "/api/scan/toy/view/full_000/click", None,
                 {"Content-Type": "text/plain"})[0] == 415
    assert c.raw("POST", "/api/scan/toy/view/..%2F..%2Fx/click",
                 {"x": 1, "y": 1, "class": 1})[0] == 400
    c.json("POST", "/api/scan/toy/view/full_000/click", {"x": 40.5, "y": 40.5, "class": 1})
    c.json("POST", "/api/scan/toy/save", {})
    allowed = (scan / "labels", scan / "annotation")
    for p in tmp_path.rglob("*"):
        if p.is_file() and (p not in before or p.stat().st_mtime_ns != before[p]):
            assert any(a in p.parents for a in allowed), p


def test_make_server_has_no_host_choice():
    import inspect
    assert "host" not in inspect.signature(make_server).parameters


def test_headless_cli_replay_and_auto(tmp_path, models):
    from typer.testing import CliRunner

    from annotate.cli import annotate_command
    import typer

    app = typer.Typer()
    app.command()(annotate_command)
    scan = F.make_toy_scan(tmp_path / "renders")
    prompts = {"views": {"full_000": [{"x": 48.5, "y": 60.5, "positive": True, "class": "Apparel"},
                                      {"x": 48.5, "y": 60.5, "positive": False, "class": "Apparel"}],
                         "full_090": {"points": [{"x": 30.5, "y": 50.5, "positive": True, "class": 3}]}}}
    pf = tmp_path / "p.json"
    pf.write_text(json.dumps(prompts))
    enc, dec = models
    r = CliRunner().invoke(app, ["--scan", "toy", "--renders", str(tmp_path / "renders"),
                                 "--prompts", str(pf), "--no-ui", "--encoder", str(enc),
                                 "--decoder", str(dec)])
    assert r.exit_code == 0, r.output
    ann = Annotation(scan, OnnxSamEngine(enc, dec), autosave=False, resume=False)
    ann.load_prompts(prompts)
    for v in ann.views:
        np.testing.assert_array_equal(fmt.read_png(fmt.label_path(scan, v)), ann.labels(v))
    lab = fmt.read_png(fmt.label_path(scan, "full_000"))
    disc = F.expected_disc(96, 96, 48.5, 60.5, F.RADII[0])  # 2 points: single-mask output
    hole = F.expected_disc(96, 96, 48.5, 60.5, F.NEG_RADIUS - 6)
    assert (lab[disc & ~F.expected_disc(96, 96, 48.5, 60.5, F.NEG_RADIUS + 6)] == 1).all()
    assert (lab[hole] != 1).all()  # the hole survives into the label map
    saved = json.loads((scan / "annotation" / "prompts.json").read_text())
    assert len(saved["views"]["full_000"]["points"]) == 2
    rec = json.loads((scan / "annotation" / "record.json").read_text())
    assert rec["engine"]["family"] == "sam"
    # --auto: body prior only, and the saved prompts stay as they are.
    r = CliRunner().invoke(app, ["--scan", "toy", "--renders", str(tmp_path / "renders"), "--auto"])
    assert r.exit_code == 0, r.output
    parts = fmt.read_png(fmt.pass_path(scan, "parts", "full_000"))
    alpha = fmt.read_png(fmt.pass_path(scan, "alpha", "full_000")) > 0
    lab = fmt.read_png(fmt.label_path(scan, "full_000"))
    np.testing.assert_array_equal(lab[alpha], parts[alpha])
    assert (lab[~alpha] == 0).all()
    assert json.loads((scan / "annotation" / "prompts.json").read_text()) == saved
    # Bad ids and bad models fail with a message, not a traceback.
    r = CliRunner().invoke(app, ["--scan", "../renders", "--renders", str(tmp_path / "renders"), "--auto"])
    assert r.exit_code == 2 and "scan id" in r.output
    r = CliRunner().invoke(app, ["--scan", "toy", "--renders", str(tmp_path / "renders"),
                                 "--encoder", str(enc), "--decoder", str(enc), "--no-ui"])
    assert r.exit_code == 2 and "unknown decoder" in r.output
    assert os.path.exists(scan / "annotation" / "record.json")


def test_security_headers_forbid_framing_and_foreign_script(served):
    srv, _ann, _scan = served
    c = Client(srv)
    for path in ("/", "/static/app.js", "/api/scan/toy/session", "/api/scan/nope/session", "/%2e%2e/x"):
        c.conn.request("GET", path, headers={"Host": f"127.0.0.1:{c.port}"})
        r = c.conn.getresponse()
        r.read()
        csp = r.getheader("Content-Security-Policy") or ""
        assert "frame-ancestors 'none'" in csp and "script-src 'self'" in csp, (path, csp)
        assert "unsafe-inline" not in csp and "unsafe-eval" not in csp
        assert r.getheader("X-Frame-Options") == "DENY", path


def test_non_finite_json_refused(served):
    srv, ann, _scan = served
    c = Client(srv)
    for body in ('{"x": NaN, "y": 3, "class": 1}', '{"x": 3, "y": Infinity, "class": 1}'):
        status, data = _post_raw(c, "/api/scan/toy/view/full_000/click", body)
        assert status == 400, data
    status, _ = _post_raw(c, "/api/scan/toy/view/full_000/stroke",
                          '{"class": 1, "radius": 3, "points": [[1, 2], [NaN, 3]]}')
    assert status == 400
    assert ann.state["views"]["full_000"]["points"] == [] and ann.state["views"]["full_000"]["strokes"] == []


def _post_raw(c, path, text):
    c.conn.request("POST", path, body=text.encode(),
                   headers={"Host": f"127.0.0.1:{c.port}", "Content-Type": "application/json"})
    r = c.conn.getresponse()
    return r.status, r.read()


def test_renders_folder_workspace(tmp_path, models):
    """One server for a renders folder: every finished scan with a safe name, opened on demand;
    a scan whose meta.json has an unsafe camera name is refused with one line."""
    from annotate.web.workspace import Workspace

    renders = tmp_path / "renders"
    F.make_toy_scan(renders, "a")
    F.make_toy_scan(renders, "b")
    evil = F.make_toy_scan(renders, "evil")
    meta = json.loads((evil / "meta.json").read_text())
    meta["cameras"][0]["name"] = "<img src=x onerror=alert(1)>"
    (evil / "meta.json").write_text(json.dumps(meta))
    (renders / "bad name").mkdir()
    (renders / "bad name" / "meta.json").write_text("{}")
    engine = OnnxSamEngine(*models)
    ws = Workspace(renders, lambda d: Annotation(d, engine), first="a")
    srv, _t = serve_background(ws, 0)
    try:
        c = Client(srv)
        assert c.json("GET", "/api/workspace") == {"scans": ["a", "b", "evil"], "first": "a"}
        st = c.json("POST", "/api/scan/b/view/full_000/click", {"x": 40.5, "y": 50.5, "class": 3})
        assert st["points"][0]["class"] == 3
        assert c.json("GET", "/api/scan/a/session")["scan_id"] == "a"
        status, data = c.raw("GET", "/api/scan/evil/session")
        assert status == 400 and b"unsafe camera name" in data and b"meta.json" in data
        status, _ = c.raw("GET", "/api/scan/nope/session")
        assert status == 404
    finally:
        srv.shutdown()
        srv.server_close()
        ws.close()
    saved = json.loads((renders / "b" / "annotation" / "prompts.json").read_text())
    assert saved["views"]["full_000"]["points"][0]["class"] == 3
