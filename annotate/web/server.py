"""Local web server for the annotator: static UI files + a small JSON API (stdlib only).

Binds 127.0.0.1 only. Serves the scans of one renders folder (or one scan); every path is
matched segment by segment against those scan ids and their view names, so nothing outside the
scan folders (and annotate/web/static) is read, and writes go only to labels/ and annotation/
through the Annotation objects. Every reply forbids framing (CSP frame-ancestors 'none',
X-Frame-Options DENY) and the page may run only its own script (CSP script-src 'self').

API (all JSON; ``S`` = scan id, ``V`` = view name):
  GET  /api/scans                          {"scans": [S, ...]} (scan ids this server may open)
  GET  /api/workspace                      {"scans": [...], "first": S}
  GET  /api/scan/S/session                 engine, views, classes, encoding progress
  GET  /api/scan/S/overview                per view: done, points, labelled share
  GET  /api/scan/S/view/V/image.png        the view's rgb
  GET  /api/scan/S/view/V/state            points, objects, done, label map (base64 uint8),
                                           unlabelled regions, per-view summary
  GET  /api/scan/S/view/V/review           disagreement with labels_fused (or the other views)
  POST /api/scan/S/view/V/click            {x, y, positive, class, object?, propagate?, box?, lift?}
                                           -> the view state + "changed": {share, region, pixels,
                                           little}: how much of the region it aimed at changed
  POST /api/scan/S/view/V/preview          {x, y, positive?, class, object?, box?} -> mask only
  POST /api/scan/S/view/V/delete           {id}
  POST /api/scan/S/view/V/uncarry          {}: take back the latest change carried into V
                                           (an edit of V: undo there brings it back)
  POST /api/scan/S/view/V/cycle            {class, object?, step?}
  POST /api/scan/S/view/V/stroke           {class|null, radius, points, lift?}
  POST /api/scan/S/view/V/done             {done}
  POST /api/scan/S/view/V/prior            {sources?: [V...]}  (default: the done views)
  POST /api/scan/S/undo | redo             {view}: the latest edit made in that view
  POST /api/scan/S/save                    write everything now
"""
from __future__ import annotations

import json
import re
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from hcdata import format as fmt

from annotate.web.api import pack, review_state, session_info, view_state, view_summary
from annotate.engines import EngineError
from annotate.session import Annotation, AnnotationError
from annotate.web.workspace import Workspace

STATIC_DIR = Path(__file__).parent / "static"
HOST = "127.0.0.1"
MAX_BODY = 1 << 20
_SEGMENT = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
# The page loads only its own files; data never becomes script, and nothing may frame it.
CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; "
       "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
          ".css": "text/css; charset=utf-8", ".png": "image/png", ".svg": "image/svg+xml"}


def _no_constant(name: str):
    raise ValueError(f"{name} is not a JSON number")


def _finite_float(text: str) -> float:
    v = float(text)
    if v in (float("inf"), float("-inf")):
        raise ValueError(f"{text[:40]} is out of range")
    return v


def _flag(body: dict, key: str, default: bool) -> bool:
    """A JSON boolean field ("done": "false" is not false, and not true either)."""
    v = body.get(key, default)
    if not isinstance(v, bool):
        raise HttpError(400, f"{key}: expected true or false, got {json.dumps(v)[:40]}")
    return v


def _int_field(body: dict, key: str, default: int, lo: int, hi: int) -> int:
    """An integer field within lo..hi (2.0 is 2; 2.5, "2", true and 1e309 are refused)."""
    v = body.get(key, default)
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
        raise HttpError(400, f"{key}: expected an integer in {lo}..{hi}, got {json.dumps(v)[:40]}")
    return v


class HttpError(Exception):
    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


class Handler(BaseHTTPRequestHandler):
    server_version = "hcdata-annotate/1"
    protocol_version = "HTTP/1.1"  # keep-alive: one TCP connection for all clicks
    disable_nagle_algorithm = True  # headers and body go out as separate writes
    ws: Workspace  # set on the subclass made by make_server
    quiet = True

    def log_message(self, fmt_, *args):
        if not self.quiet:
            super().log_message(fmt_, *args)

    # ------------------------------------------------------------ plumbing
    def _send(self, status: int, body: bytes, ctype: str) -> None:
        ann = getattr(self, "_ann", None)
        if self.command == "POST" and status < 400 and ann is not None:
            # acknowledge an edit only once it is durable (journal fsynced; persistence.py)
            try:
                ann.make_durable()
            except OSError as e:
                status, ctype = 500, "application/json"
                body = json.dumps({"error": f"edit not saved: {fmt.with_path(e, ann.journal_path)}"}).encode()
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Content-Security-Policy", CSP)
        self.send_header("X-Frame-Options", "DENY")
        self.send_header("Referrer-Policy", "no-referrer")
        if getattr(self, "_closing", False):
            self.send_header("Connection", "close")
        if hasattr(self, "_t0"):  # handler time and the decoder's share of it, in ms
            total = 1e3 * (time.perf_counter() - self._t0)
            dec = 1e3 * (self._engine_s() - self._d0)
            self.send_header("Server-Timing", f"app;dur={total:.2f}, decode;dur={dec:.2f}")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _engine_s(self) -> float:
        return self.ws.engine.decode_s if self.ws.engine is not None else 0.0

    def _json(self, obj, status: int = 200) -> None:
        self._send(status, json.dumps(obj, separators=(",", ":")).encode(), "application/json")

    def _segments(self) -> list[str]:
        """The path as checked segments. Percent-escapes, dot segments, empty segments and
        backslashes are refused outright: no legitimate URL of this API needs them."""
        path = self.path.split("?", 1)[0].split("#", 1)[0]
        if "%" in path or "\\" in path or not path.startswith("/"):
            raise HttpError(400, "escaped or malformed path")
        segs = path.split("/")[1:]
        if segs == [""]:
            return []
        for s in segs:
            if not _SEGMENT.match(s) or ".." in s:
                raise HttpError(400, f"bad path segment {s!r}")
        return segs

    def _check_host(self) -> None:
        # Refuse other Host names (DNS rebinding: a web page must not reach this server).
        host = (self.headers.get("Host") or "").lower()
        port = self.server.server_address[1]
        if host not in {f"127.0.0.1:{port}", f"localhost:{port}"}:
            raise HttpError(403, "unexpected Host header")

    def _body(self) -> bytes:
        try:
            n = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            n = -1
        if not 0 <= n <= MAX_BODY:
            self._closing = True  # the body stays unread: this connection cannot go on
            raise HttpError(413 if n > 0 else 400, "bad or too large Content-Length")
        return self.rfile.read(n)

    def _json_body(self, raw: bytes) -> dict:
        if (self.headers.get("Content-Type") or "").split(";")[0].strip() != "application/json":
            raise HttpError(415, "POST bodies are application/json")
        try:
            data = json.loads(raw or b"{}", parse_constant=_no_constant, parse_float=_finite_float)
        except ValueError as e:  # JSONDecodeError, NaN / Infinity, and 1e309 (a float overflow)
            raise HttpError(400, f"bad JSON: {e}") from None
        except RecursionError:
            raise HttpError(400, "bad JSON: nested too deeply") from None
        if not isinstance(data, dict):
            raise HttpError(400, "expected a JSON object")
        return data

    def _handle(self, method: str) -> None:
        self._closing = False
        self._t0, self._d0 = time.perf_counter(), self._engine_s()
        self._ann = None
        try:
            raw = self._body() if method == "POST" else b""  # first: keeps keep-alive in sync
            self._check_host()
            segs = self._segments()
            self._route(method, segs, self._json_body(raw) if method == "POST" else {})
            if self._ann is not None:
                self._ann.save_pending()  # prompts.json after the reply (the journal made it durable)
        except HttpError as e:
            self._json({"error": str(e)}, e.status)
        except AnnotationError as e:
            self._json({"error": str(e)}, 400)
        except fmt.FormatError as e:
            self._json({"error": str(e)}, 400)
        except EngineError as e:
            self._json({"error": str(e)}, 500)
        except (BrokenPipeError, ConnectionResetError):
            pass
        except Exception as e:  # report, keep serving
            self._json({"error": f"{type(e).__name__}: {e}"}, 500)

    def do_GET(self):
        self._handle("GET")

    def do_HEAD(self):
        self._handle("GET")

    def do_POST(self):
        self._handle("POST")

    # ------------------------------------------------------------ routes
    def _route(self, method: str, segs: list[str], body: dict) -> None:
        if method == "GET" and segs == ["favicon.ico"]:
            return self._send(204, b"", "image/x-icon")
        if method == "GET" and segs in ([], ["index.html"]):
            return self._static("index.html")
        if method == "GET" and len(segs) == 2 and segs[0] == "static":
            return self._static(segs[1])
        if method == "GET" and segs == ["api", "scans"]:
            return self._json({"scans": self.ws.scans()})
        if method == "GET" and segs == ["api", "workspace"]:
            return self._json({"scans": self.ws.scans(), "first": self.ws.first})
        if len(segs) < 4 or segs[:2] != ["api", "scan"]:
            raise HttpError(404, "not found")
        try:
            ann = self._ann = self.ws.get(segs[2])
        except KeyError:
            raise HttpError(404, f"no scan {segs[2]!r} on this server") from None
        rest = segs[3:]
        if method == "GET" and rest == ["session"]:
            return self._json(session_info(ann))
        if method == "GET" and rest == ["overview"]:
            with ann.lock:
                return self._json({"views": {v: view_summary(ann, v) for v in ann.views}})
        if method == "POST" and rest in (["undo"], ["redo"]):
            view = body.get("view")
            if view is not None and view not in ann.views:
                raise HttpError(404, "no such view in this session")
            touched = ann.undo(view) if rest[0] == "undo" else ann.redo(view)
            out = view_state(ann, view) if view in ann.views else {}
            step = getattr(ann, "last_step", None) if touched else None
            return self._json(dict(out, touched=touched, step=step))
        if method == "POST" and rest == ["save"]:
            paths = ann.flush(all_views=_flag(body, "all", True))
            return self._json({"written": [str(p.relative_to(ann.scan_dir)) for p in paths]})
        if len(rest) == 3 and rest[0] == "view":
            view, action = rest[1], rest[2]
            if view not in ann.views:
                raise HttpError(404, f"no view {view!r} in this session")
            return self._view(ann, method, view, action, body)
        raise HttpError(404, "not found")

    def _view(self, ann: Annotation, method: str, view: str, action: str, body: dict) -> None:
        if method == "GET" and action == "image.png":
            data = fmt.pass_path(ann.scan_dir, "rgb", view).read_bytes()
            return self._send(200, data, "image/png")
        if method == "GET" and action == "state":
            return self._json(view_state(ann, view))
        if method == "GET" and action == "review":
            return self._json(review_state(ann, view))
        if method != "POST":
            raise HttpError(405 if action in {"click", "delete", "cycle", "stroke", "done", "prior", "uncarry",
                                              "preview"} else 404, "not found")
        try:
            extra = {}
            if action == "click":
                extra = ann.click(view, body.get("x", 0), body.get("y", 0), _flag(body, "positive", True),
                                  body["class"], _int_field(body, "object", 0, 0, 999),
                                  propagate=_flag(body, "propagate", True), box=body.get("box"),
                                  lift=None if body.get("lift") is None else _flag(body, "lift", False))
            elif action == "preview":
                mask = ann.preview(view, body.get("x", 0), body.get("y", 0),
                                   _flag(body, "positive", True), body["class"],
                                   _int_field(body, "object", 0, 0, 999), box=body.get("box"))
                return self._json({"view": view, "mask": None if mask is None else pack(mask)})
            elif action == "uncarry":
                extra = {"uncarried": ann.drop_carried(view)}
            elif action == "delete":
                extra = {"touched": ann.delete_point(view, str(body["id"]))}
            elif action == "cycle":
                extra = {"choice": ann.cycle_mask(view, body["class"], _int_field(body, "object", 0, 0, 999),
                                                  _int_field(body, "step", 1, -1000, 1000))}
            elif action == "stroke":
                lift = None if body.get("lift") is None else _flag(body, "lift", False)  # None: the default
                extra = {"id": ann.stroke(view, body.get("class"), body.get("radius", 5),
                                          body["points"], lift=lift)}
            elif action == "done":
                ann.set_done(view, _flag(body, "done", True))
            elif action == "prior":
                extra = {"prior_from": ann.set_prior_from(view, body.get("sources"))}
            else:
                raise HttpError(404, "not found")
        except (KeyError, TypeError, ValueError) as e:
            if isinstance(e, AnnotationError):
                raise
            raise HttpError(400, f"bad request body: {e!r}"[:300]) from None
        self._json(dict(view_state(ann, view), **extra))

    def _static(self, name: str) -> None:
        p = STATIC_DIR / name
        if p.suffix not in _TYPES or not p.is_file() or p.parent != STATIC_DIR:
            raise HttpError(404, "not found")
        self._send(200, p.read_bytes(), _TYPES[p.suffix])


class AnnotateServer(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = False


def as_workspace(target) -> Workspace:
    return target if isinstance(target, Workspace) else Workspace(None, None, first=target,
                                                                   background=False)


def make_server(target, port: int = 0, quiet: bool = True) -> AnnotateServer:
    """A server bound to 127.0.0.1:port (0 picks a free port) for a Workspace or one Annotation."""
    handler = type("BoundHandler", (Handler,), {"ws": as_workspace(target), "quiet": quiet})
    return AnnotateServer((HOST, int(port)), handler)


def serve_background(target, port: int = 0, encode: bool = True,
                     writer: bool = True) -> tuple[AnnotateServer, threading.Thread]:
    """Start the server (and the encoder and autosave threads) without blocking."""
    srv = make_server(target, port)
    ws = srv.RequestHandlerClass.ws
    for ann in ws.sessions():
        ann.defer_prompt_save = True
        if encode:
            threading.Thread(target=ann.encode_all, name="annotate-encoder", daemon=True).start()
        if writer:
            ann.start_writer()
    ws.background = encode or writer
    t = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.1},
                         name="annotate-http", daemon=True)
    t.start()
    return srv, t
