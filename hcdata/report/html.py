"""The report page: one static, self-contained HTML file (no server, no network).

Every string that comes from data is escaped (``html.escape``); ids were validated by collect.
The inline script sorts and filters rows by moving and hiding existing elements and only ever
writes text (``textContent``); a Content-Security-Policy allows that script and style by hash
and nothing else (no network, images from the report folder only).
"""
from __future__ import annotations

import base64
import hashlib
import os
import shlex
from html import escape
from pathlib import Path

from .flags import FLAGS, RULES

COLUMNS = ("thumbnail", "scan", "source", "mesh", "body", "scan-to-body", "status", "labelled",
           "label source", "consistency", "split / shard", "flags")

_CSS = """
body{font:13px system-ui,sans-serif;margin:16px;color:#222}
h1{font-size:20px;margin:0 0 4px} h2{font-size:16px;margin:18px 0 6px}
table{border-collapse:collapse;width:100%} th,td{border-bottom:1px solid #ddd;padding:3px 6px;
text-align:left;vertical-align:top} th{background:#f3f3f3;cursor:pointer;position:sticky;top:0;user-select:none}
th[aria-sort=ascending]::after{content:" \\25B2"} th[aria-sort=descending]::after{content:" \\25BC"}
td.n{text-align:right;font-variant-numeric:tabular-nums;white-space:nowrap} img.t{display:block;height:64px}
.flag{display:inline-block;border-radius:3px;padding:0 4px;margin:1px;color:#fff;background:#888;font-size:11px}
.flag.misaligned,.flag.failed{background:#c0392b}.flag.inconsistent{background:#d35400}
.flag.unlabelled{background:#7f8c8d}.flag.untextured{background:#8e7cc3}.flag.duplicate{background:#2e86c1}
.why{color:#555;font-size:11px;display:block} code{font-size:11px;user-select:all;background:#f6f6f6}
.ex{color:#c0392b;font-weight:600} .plots{display:flex;flex-wrap:wrap;gap:12px}
.plots figure{margin:0;border:1px solid #ddd;padding:6px} .plots svg{max-width:100%;height:auto}
#bar{margin:8px 0;display:flex;gap:12px;align-items:center;flex-wrap:wrap} dl{margin:0}
dt{font-weight:600} dd{margin:0 0 4px 12px;color:#444} .muted{color:#888}
"""

_JS = """
(function(){
var tbody=document.querySelector('#scans tbody'),rows=Array.prototype.slice.call(tbody.rows);
var q=document.getElementById('q'),count=document.getElementById('count');
var boxes=Array.prototype.slice.call(document.querySelectorAll('#bar input[type=checkbox]'));
function apply(){
  var text=q.value.trim().toLowerCase(),want=boxes.filter(function(b){return b.checked;})
    .map(function(b){return b.value;}),shown=0;
  rows.forEach(function(r){
    var flags=(r.getAttribute('data-flags')||'').split(' ');
    var ok=(!text||r.textContent.toLowerCase().indexOf(text)>=0)&&
      want.every(function(f){return flags.indexOf(f)>=0;});
    r.hidden=!ok; if(ok)shown++;});
  count.textContent=shown+' of '+rows.length+' scans shown';}
function sortBy(th,k){
  var dir=th.getAttribute('aria-sort')==='ascending'?-1:1;
  document.querySelectorAll('#scans th').forEach(function(h){h.removeAttribute('aria-sort');});
  th.setAttribute('aria-sort',dir>0?'ascending':'descending');
  function key(r){var v=r.cells[k].getAttribute('data-sort');if(v===null)v=r.cells[k].textContent;
    var x=Number(v);return v!==''&&isFinite(x)?x:v;}
  rows.sort(function(a,b){var x=key(a),y=key(b);
    if(typeof x===typeof y)return (x<y?-1:x>y?1:0)*dir; return (typeof x==='number'?-1:1)*dir;});
  rows.forEach(function(r){tbody.appendChild(r);});}
document.querySelectorAll('#scans th').forEach(function(th,k){
  th.addEventListener('click',function(){sortBy(th,k);});});
q.addEventListener('input',apply); boxes.forEach(function(b){b.addEventListener('change',apply);});
apply();
})();
"""


def _h(x) -> str:
    return escape(str(x), quote=True)


def _fmt(x, spec: str = ".3f", none: str = "—") -> str:
    return none if x is None else format(x, spec)


def _units(extent: float | None) -> str:
    """The longest side of a standing human in source units, and the units that makes likely."""
    if not extent:
        return "—"
    for lo, hi, unit in ((0.5, 3.0, "m"), (50, 300, "cm"), (500, 3000, "mm")):
        if lo <= extent <= hi:
            return f"{extent:.3g} ({unit})"
    return f"{extent:.3g} (units?)"


def _td(content: str, sort=None, cls: str = "") -> str:
    s = "" if sort is None else f' data-sort="{_h(sort)}"'
    c = f' class="{cls}"' if cls else ""
    return f"<td{s}{c}>{content}</td>"


def _row(r: dict, ctx: dict) -> str:
    sid = r["id"]
    out_dir, renders = ctx["out_dir"], ctx["renders"]
    thumb = f'<img class="t" alt="{_h(sid)}" src="{_h(r["thumb"])}">' if r.get("thumb") else ""
    links = []
    sheet = ctx["sheets"].get(sid)
    if sheet:
        links.append(f'<a href="{_h(Path(os.path.relpath(sheet, out_dir)).as_posix())}">contact sheet</a>')
    elif r["status"] == "rendered":
        links.append(f'<code>hcdata preview {_h(shlex.quote(str(Path(renders) / sid)))}</code>')
    if r["status"] == "rendered":
        cmd = f"hcdata annotate --scan {shlex.quote(sid)} --renders {shlex.quote(str(renders))}"
        links.append(f"<code>{_h(cmd)}</code>")
    excl = ctx["excluded"].get(sid)
    scan = f"<b>{_h(sid)}</b>" + (f' <span class="ex">excluded: {_h(excl)}</span>' if excl else "")
    scan += "".join(f"<span class=why>{x}</span>" for x in links)
    med, p95, size = r.get("s2b_median"), r.get("s2b_p95"), r.get("body_size")
    rel = f"<span class=why>{med / size:.1%} / {p95 / size:.1%} of body</span>" if size and med is not None \
        and p95 is not None else ""
    nv = r.get("n_views") or 0
    lab, fused = len(r.get("labelled") or []), len(r.get("fused") or [])
    flags = r.get("flags", [])
    flag_html = "".join(f'<span class="flag {_h(f)}" title="{_h(RULES[f])}">{_h(f)}</span>'
                        f'<span class=why>{_h(why)}</span>' for f, why in flags)
    status = r["status"] + (f'<span class=why>{_h(r["failure"])}</span>' if r.get("failure") else "")
    cells = [
        _td(thumb, len(flags)),
        _td(scan, sid),
        _td(f'{_h(r.get("layout", ""))}<span class=why>{_h(r.get("mesh", ""))}</span>', r.get("layout", "")),
        _td(f'{_h(_fmt(r.get("n_faces"), ","))} faces<span class=why>'
            f'{"textured" if r.get("textured") else "untextured" if r.get("textured") is False else "—"}'
            f', side {_h(_units(r.get("extent")))}</span>', r.get("n_faces") or 0),
        _td(_h(r.get("body_kind", "—")), r.get("body_kind", "")),
        _td(f"{_fmt(med)} / {_fmt(p95)}{rel}", med / size if size and med is not None else -1, "n"),
        _td(status, r["status"]),
        _td(f"{lab} / {nv}" + (f"<span class=why>fused {fused} / {nv}</span>" if fused else ""), lab, "n"),
        _td(_h(", ".join(r.get("label_source") or []) or "—"), ",".join(r.get("label_source") or [])),
        _td(f'{_fmt(r.get("consistency"))}<span class=why>agreement {_fmt(r.get("agreement"))}</span>',
            r.get("consistency") if r.get("consistency") is not None else -1, "n"),
        _td(f'{_h(r.get("split") or "—")}<span class=why>{_h(r.get("shard") or "not packed")}</span>',
            r.get("split") or ""),
        _td(flag_html or '<span class="muted">none</span>', len(flags)),
    ]
    return f'<tr id="scan-{_h(sid)}" data-flags="{_h(" ".join(f for f, _ in flags))}">{"".join(cells)}</tr>'


def _csp_hash(text: str) -> str:
    return "'sha256-" + base64.b64encode(hashlib.sha256(text.encode()).digest()).decode() + "'"


def render_page(rows: list[dict], plots: list[tuple[str, str | None]], ctx: dict) -> str:
    """The whole page as a string. ctx: out_dir, renders, shards, excluded {id: reason},
    sheets {id: path}, problems [str], summary {label: value}."""
    counts = {f: sum(any(x == f for x, _ in r.get("flags", [])) for r in rows) for f in FLAGS}
    # Styles: matplotlib's SVG carries style attributes, so inline styles are allowed; scripts
    # only by hash (this page's one script), nothing may be fetched from the network.
    csp = (f"default-src 'none'; img-src 'self' file: data:; style-src 'unsafe-inline'; "
           f"script-src {_csp_hash(_JS)}; base-uri 'none'; form-action 'none'")
    bar = "".join(f'<label title="{_h(RULES[f])}"><input type="checkbox" value="{f}"> {f} ({counts[f]})</label>'
                  for f in FLAGS)
    rules = "".join(f"<dt>{f} ({counts[f]})</dt><dd>{_h(RULES[f])}</dd>" for f in FLAGS)
    figs = "".join(f"<figure><figcaption>{_h(t)}</figcaption>{svg}</figure>" if svg else
                   f'<figure><figcaption>{_h(t)}</figcaption><p class="muted">no data</p></figure>'
                   for t, svg in plots)
    summary = " · ".join(f"{_h(k)}: {_h(v)}" for k, v in ctx["summary"].items())
    problems = "".join(f"<li>{_h(p)}</li>" for p in ctx["problems"][:500])
    if len(ctx["problems"]) > 500:
        problems += f"<li>… and {len(ctx['problems']) - 500} more (printed by hcdata report)</li>"
    head = "".join(f"<th>{_h(c)}</th>" for c in COLUMNS)
    body = "\n".join(_row(r, ctx) for r in rows)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta http-equiv="Content-Security-Policy" content="{_h(csp)}">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>hcdata report: {_h(ctx["renders"])}</title><style>{_CSS}</style></head><body>
<h1>Dataset report</h1><div class="muted">{_h(ctx["renders"])} · {summary}</div>
<h2>Flags</h2><dl>{rules}</dl>
<h2>Dataset</h2><div class="plots">{figs}</div>
{f"<h2>Problems</h2><ul>{problems}</ul>" if problems else ""}
<h2>Scans</h2>
<div id="bar"><input id="q" type="search" placeholder="filter (any text in the row)" size="32">
<span>only rows flagged:</span>{bar}<span id="count"></span></div>
<table id="scans"><thead><tr>{head}</tr></thead><tbody>
{body}
</tbody></table>
<script>{_JS}</script></body></html>
"""
