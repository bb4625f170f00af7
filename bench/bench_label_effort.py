"""Annotation effort: simulated clicks to label synthetic humans, per-view tool vs propagation.

    PYTHONPATH=. .venv/bin/python bench/bench_label_effort.py [--scans 6] [--seed 11]
        [--engines model|classical,sam] [--encoder E.onnx --decoder D.onnx] [--work DIR]
        [--renders DIR] [--thresholds 0.85,0.9,0.95] [--order select|cover]

Engine: the model `hcdata models get` installed (MobileSAM), when there is one; else the
classical engine and the tests' tiny SAM-format model. ``--renders DIR``: label rendered scans
that carry a gt_labels pass (other people's, e.g. the devdata avatars) instead of synthetic ones.

Scans: ``hcdata synth`` humans (seed 11: the tests use 0, 4 and 7), rendered at 128² with the
36-view rig; the 8 views ``annotate`` picks by default (annotate.state.prompts.select_views). Ground truth: the
``gt_labels`` pass when the render has it, else drawn here from synth's ``gt_parts.npy`` with the
renderer's own face-id draw and the ``parts`` pass's nearest-corner rule (:func:`render_gt`).

The annotator is annotate/simulate.py (RITM/SimpleClick protocol, 20 clicks per class per view).
Views are labelled in the order select_views gives (``--order cover``: next the view the labels
so far reach least); in each, every ground-truth class, largest first. Modes (start map and
automatic prompts of a view, from the views finished before it):
  a0 per view, SAM's own candidate (predicted IoU): a per-image SAM tool, the baseline;
  a  per view: nothing is carried between views, annotate's candidate choice by class;
  b  3D click propagation as annotate does today: each click lifted through depth and added to
     the views not yet labelled that see its surface point (session.propagate_point rule);
  c  mask propagation: the finished views' labels carried into the next view - through the
     scan's triangles when hcdata.labels and the face_id pass are there (per-triangle vote of
     the finished views, 2 rings of fill for triangles too small to hold a pixel, as
     propagate_mask), else warped through depth (consistency.warp_labels); each carried class
     becomes that class's prompt there (interior points of its parts + the carried mask as
     mask_input) and the engine's answer its start;
  d  c over a pre-label map (classes nothing carries start from the pre-labels); pre-labels:
     the body prior (``parts`` pass) and, when rendered, the garment-aware ``prior`` pass;
  e  d with fusion: the fused labels of the finished views (hcdata.labels.fuse_maps: every
     triangle no finished view saw filled from its neighbours; fallback warp_labels) are the
     start labels themselves, over the pre-labels; clicks refine them, prompted with their mask.
A clicked class's mask is the engine's answer to its prompt and replaces the start's pixels of
that class; the classical engine takes no mask prompt, so its first click re-segments the class
from points alone.
NoC@t: clicks per scan with every class stopping at IoU t (a capped class counts 20).
mIoU@B: the scan's 8 label maps after its B-th click in the t = 0.90 run (views not reached yet
hold their start map; a run that ends before B clicks counts its final maps).
mIoU: per scan, classes present in its ground truth, pixels pooled over the 8 views, scan
pixels only (background outside the scan mask is given), then averaged over scans.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("PYGLET_HEADLESS", "1")

from annotate.views import consistency  # noqa: E402
from annotate.engines import make_engine  # noqa: E402
from annotate.state.prompts import select_views  # noqa: E402
from annotate.views.propagation import _view_cos  # noqa: E402
from annotate.simulate import CAP, ClassPrompt, Click, interior_points, simulate_view  # noqa: E402
from annotate.simulate_session import Truth, miou  # noqa: E402
from annotate.simulate_session import confusion as scan_confusion  # noqa: E402
from annotate.views.surface import mask_box  # noqa: E402
from hcdata.classes import CLASS_NAMES, IGNORE, NUM_CLASSES, body_prior_labels  # noqa: E402
from hcdata.renders import load_scan  # noqa: E402

MODES = ("a0", "a", "b", "c", "d", "e")  # a0: a with SAM's own candidate pick (per-image tools)
IMPL = {  # which code each mode runs; (c)-(e) depend on whether hcdata.labels is there
    "a0": "per view, no propagation, SAM's candidate by predicted IoU (a per-image SAM tool)",
    "a": "per view, no propagation",
    "b": "clicks lifted through depth (session.propagate_point)",
    "surface": {
        "c": "masks lifted to the scan's triangles (hcdata.labels vote, 2 rings of fill) and drawn",
        "d": "c + pre-labels",
        "e": "d + fusion: hcdata.labels.fuse_maps of the finished views as start labels",
    },
    "warp": {
        "c": "masks warped through depth (annotate.views.consistency.warp_labels)",
        "d": "c + pre-labels",
        "e": "d + warped labels of all finished views as start labels (warp_labels)",
    },
}


# ---------------------------------------------------------------- data
def prepare(work: Path, n: int, seed: int, size: int) -> list[Path]:
    """Synth humans + 36-view renders under ``work`` (reused when already there)."""
    from hcdata.render import RenderOptions, render_all
    from hcdata.render.rig import RigConfig
    from hcdata.scans import discover_scans
    from hcdata.synth import write_samples

    samples, renders = work / "samples", work / "renders"
    if not samples.is_dir() or len(list(samples.iterdir())) < n:
        write_samples(samples, n, seed=seed)
    ids = sorted(p.name for p in samples.iterdir() if p.is_dir())[:n]
    res = render_all([s for s in discover_scans(samples) if s.scan_id in ids], renders,
                     RenderOptions(rig=RigConfig(width=size, height=size)))
    bad = [(r.scan_id, r.reason) for r in res if r.status == "failed"]
    if bad:
        raise SystemExit(f"bench: render failed: {bad}")
    return [renders / i for i in ids]


def render_gt(scan, views: list[str]) -> dict[str, np.ndarray]:
    """Ground-truth class maps from the scan's ``gt_parts.npy`` (one class per mesh vertex),
    drawn like the ``parts`` pass: the renderer's exact triangle ids, then the label of the
    triangle corner nearest the hit."""
    from hcdata.geometry import transform_points
    from hcdata.render import shading
    from hcdata.render.raster_gl import FaceIdRenderer
    from hcdata.scans import load_scan_mesh

    mesh_path = Path(scan.meta["source"]["mesh"])
    gt_path = mesh_path.parent / "gt_parts.npy"
    if not gt_path.is_file():
        raise SystemExit(f"bench: {gt_path}: no ground truth beside the scan's mesh")
    mesh = load_scan_mesh(mesh_path)
    gt = np.load(gt_path, allow_pickle=False)
    if gt.shape != (len(mesh.vertices),) or gt.max() >= NUM_CLASSES:
        raise SystemExit(f"bench: {gt_path}: {gt.shape} labels (max {gt.max()}) for "
                         f"{len(mesh.vertices)} mesh vertices")
    verts = transform_points(scan.normalization.matrix, mesh.vertices)
    surf = shading.Surface.from_arrays(verts, mesh.faces, vertex_labels=gt.astype(np.uint8))
    cam0 = scan.camera(views[0])
    out = {}
    with FaceIdRenderer(cam0.width, cam0.height) as r:
        r.set_mesh("scan", verts, mesh.faces, double_sided=bool(scan.meta["stats"]["double_sided"]))
        for v in views:
            cam = scan.camera(v)
            hits = shading.intersect(surf, r.face_ids("scan", cam.K, cam.w2c), cam.K, cam.w2c)
            out[v] = shading.scatter(hits, shading.labels(surf, hits), 0, np.uint8)
    return out


class ScanData:
    """One scan's 8 views: pixels, ground truth, pre-labels, and per-engine embeddings."""

    def __init__(self, scan_dir: Path):
        self.scan = load_scan(scan_dir)
        self.views = select_views(self.scan)
        s = self.scan
        self.px = {v: {"cam": s.camera(v), "rgb": s.read(v, "rgb"), "alpha": s.read(v, "alpha") > 0,
                       "depth": s.read(v, "depth")} for v in self.views}
        self.gt_source = "gt_labels pass" if "gt_labels" in s.passes else "drawn from gt_parts.npy"
        gts = ({v: s.read_stored(v, "gt_labels") for v in self.views} if "gt_labels" in s.passes
               else render_gt(s, self.views))
        for v, p in self.px.items():
            if "gt_labels" not in s.passes and not np.array_equal(gts[v] > 0, p["alpha"]):
                raise SystemExit(f"bench: {s.path}/{v}: ground-truth draw does not cover the alpha pass")
            p["gt"] = np.where(p["alpha"], gts[v], IGNORE).astype(np.uint8)
            p["valid"] = p["alpha"] & (p["gt"] != IGNORE)
        self.prelabels = {}
        if "parts" in s.passes:  # renders made without a body have no body prior
            self.prelabels["body"] = {v: body_prior_labels(self.px[v]["alpha"], s.read(v, "parts"))
                                      for v in self.views}
        if "prior" in s.passes:  # garment-aware prior (branch `prior`), when rendered
            self.prelabels["garment"] = {v: s.read_stored(v, "prior") for v in self.views}
        self.embs: dict[str, dict] = {}
        self.surf = None  # hcdata.labels' view of the scan's triangles, when rendered with face_id
        try:
            from hcdata.labels.surface import open_surface
        except ImportError:
            open_surface = None
        if open_surface is not None and "face_id" in s.passes:
            self.surf = open_surface(s)
        self.impl = "surface" if self.surf is not None else "warp"
        self._lifted: dict = {}

    def embed(self, key: str, engine) -> dict:
        if key not in self.embs:
            self.embs[key] = {v: engine.encode(self.px[v]["rgb"]) for v in self.views}
        return self.embs[key]

    def carried(self, u: str, finished: dict[str, np.ndarray], fuse: bool) -> np.ndarray:
        """Labels of the finished views in view u (255 where none applies): through the scan
        surface when hcdata.labels is there (``fuse``: fuse_maps, every unseen triangle filled
        from its neighbours; else the vote with 2 rings of fill, the reach of propagate_mask),
        else warped through depth. Cached per set of finished views (reset by run_scan)."""
        p = self.px[u]
        if not finished:
            return np.where(p["alpha"], IGNORE, 0).astype(np.uint8)
        if self.surf is None:
            return self.warp(u, finished)
        from hcdata.labels.fuse import fuse_maps
        from hcdata.labels.surface import face_labels, fill_unseen, render_labels, seen_faces, vote

        # keyed by the maps' contents: the same views with other labels (a view being labelled,
        # its start map) must not hit the entry of their finished labels
        key = (tuple((v, hash(m.tobytes())) for v, m in finished.items()), fuse)
        if key not in self._lifted:
            if fuse:
                self._lifted[key] = fuse_maps(self.surf, finished)[0]
            else:
                unseen = ~seen_faces(self.surf, finished)
                self._lifted[key] = fill_unseen(self.surf, face_labels(vote(self.surf, finished)),
                                                max_rounds=2, fillable=unseen)[0]
        lab = render_labels(self.surf, self._lifted[key], u)
        return np.where(p["alpha"], lab, 0).astype(np.uint8)

    def warp(self, u: str, finished: dict[str, np.ndarray]) -> np.ndarray:
        """Labels of the finished views warped into view u (255 where none reaches)."""
        p = self.px[u]
        srcs = sorted(finished, key=lambda s: -_view_cos(p["cam"], self.px[s]["cam"]))
        sources = [(self.px[s]["cam"].K, self.px[s]["cam"].w2c, self.px[s]["depth"], finished[s])
                   for s in srcs]
        w = consistency.warp_labels(p["cam"].K, p["cam"].w2c, p["depth"], sources)
        return np.where(p["alpha"], w, 0).astype(np.uint8)


def scan_miou(sd: ScanData, maps: dict[str, np.ndarray]) -> float:
    """Mean over the scan's ground-truth classes of IoU pooled over its views (scan pixels)."""
    return miou(confusion(sd, maps))


# ---------------------------------------------------------------- one simulated annotation
def carried_prompt(m: np.ndarray, family: str, apply: bool) -> ClassPrompt:
    """A carried (or pre-labelled) class mask as its prompt, the way annotate's lifted entries
    prompt the engine (annotate.views.surface.prompt_from_projection): SAM gets the interior-most
    point, the mask's box and the mask; the classical engine the interior points of its parts."""
    if family in ("sam", "sam2"):
        return ClassPrompt(interior_points(m, 1), m, apply=apply, box=mask_box(m))
    return ClassPrompt(interior_points(m), m, apply=apply)


def start_state(sd: ScanData, u: str, mode: str, finished: dict, propagated: dict,
                prelabel: str | None, family: str = "sam") -> tuple[np.ndarray, dict[int, ClassPrompt]]:
    """The view's start map and automatic prompts in a mode (module docstring)."""
    p = sd.px[u]
    empty = np.where(p["alpha"], IGNORE, 0).astype(np.uint8)
    if mode in ("a", "a0"):
        return empty, {}
    if mode == "b":
        return empty, {c: ClassPrompt(points=list(pts), apply=True)
                       for c, pts in propagated[u].items() if any(q.positive for q in pts)}
    warped = sd.carried(u, finished, fuse=mode == "e")
    inside = p["alpha"] & (warped != IGNORE)
    classes = [int(c) for c in np.unique(warped[inside])]
    prompts = {c: carried_prompt(warped == c, family, True) for c in classes}
    if mode == "c":
        return empty, prompts
    pre = (sd.prelabels[prelabel][u].copy() if prelabel != "none"
           else np.full(p["alpha"].shape, IGNORE, np.uint8))  # prior off
    pre[~p["alpha"]] = 0
    if mode == "e":
        pre[inside] = warped[inside]
        prompts = {}
    for c in np.unique(pre[p["alpha"] & (pre != IGNORE)]):
        c = int(c)
        if c not in prompts:  # clicked later: prompted with its start mask
            prompts[c] = carried_prompt(pre == c, family, False)
    return pre, prompts


def next_view(sd: ScanData, mode: str, finished: dict, order: str) -> str:
    """The next view to label: in select_views order, or ("cover") the view whose scan pixels
    the finished views' labels reach least (mode a carries nothing: select_views order)."""
    todo = [v for v in sd.views if v not in finished]
    if order == "select" or mode in ("a", "a0") or not finished:
        return todo[0]

    def reached(u):
        lab = sd.carried(u, finished, fuse=False)
        a = sd.px[u]["alpha"]
        return float(((lab != IGNORE) & a).sum() / max(int(a.sum()), 1))
    return min(todo, key=lambda u: (reached(u), sd.views.index(u)))


def run_scan(sd: ScanData, engine, embs: dict, mode: str, budgets: tuple[int, ...] = (),
             prelabel: str | None = None, target: float = 0.90,
             thresholds: tuple[float, ...] = (0.85, 0.90), order: str = "select") -> dict:
    """One simulated annotation of a scan; NoC at every threshold from its one click sequence."""
    finished: dict[str, np.ndarray] = {}
    sd._lifted.clear()
    propagated = {v: {} for v in sd.views}
    snaps: dict[int, float] = {}
    state = {"clicks": 0, "view": None}
    noc = {t: 0 for t in thresholds}
    capped = failures = 0

    def current_maps(lab_now):
        maps = dict(finished)
        if state["view"] is not None:
            maps[state["view"]] = lab_now
        # what the tool shows in the views not reached yet: with masks carried (c-e) the view
        # being labelled counts as it is now (the UI lifts every click at once)
        live = dict(maps) if mode in ("c", "d", "e") else finished
        for u in sd.views:
            if u not in maps:  # not reached yet: its start map as of now
                start, prompts = start_state(sd, u, mode, live, propagated, prelabel, engine.family)
                maps[u] = simulate_view(engine, embs[u], sd.px[u]["alpha"], sd.px[u]["gt"], start,
                                        prompts, target=0.0, evidence=evidence(u)).labels
        return maps

    def on_click(c, click, lab):
        state["clicks"] += 1
        v = state["view"]
        if mode == "b":
            pv = sd.px[v]
            X = consistency.lift(pv["cam"].K, pv["cam"].w2c, pv["depth"], click.x, click.y)
            for u in sd.views:
                if X is None or u in finished or u == v:
                    continue
                pu = sd.px[u]
                hit = consistency.visible_at(pu["cam"].K, pu["cam"].w2c, pu["depth"], X)
                if hit is not None:
                    propagated[u].setdefault(c, []).append(Click(hit[0], hit[1], click.positive))
        if state["clicks"] in budgets:
            snaps[state["clicks"]] = scan_miou(sd, current_maps(lab))

    def evidence(u):  # the pre-label layer the session's candidate choice reads
        if prelabel in (None, "none") or prelabel not in sd.prelabels:
            return None
        return sd.prelabels[prelabel][u]

    if 0 in budgets:
        snaps[0] = scan_miou(sd, current_maps(None))
    while len(finished) < len(sd.views):
        v = next_view(sd, mode, finished, order)
        state["view"] = v
        start, prompts = start_state(sd, v, mode, finished, propagated, prelabel, engine.family)
        r = simulate_view(engine, embs[v], sd.px[v]["alpha"], sd.px[v]["gt"], start, prompts,
                          target=target, cap=CAP, on_click=on_click, thresholds=thresholds,
                          evidence=evidence(v), choice=mode != "a0")
        finished[v] = r.labels
        capped += len(r.capped)
        failures += r.engine_failures
        for t in thresholds:
            noc[t] += sum(r.reached[t].values())
    for b in budgets:
        snaps.setdefault(b, scan_miou(sd, finished))
    return {"noc": noc, "clicks": state["clicks"], "miou": scan_miou(sd, finished),
            "order": list(finished),
            "snapshots": snaps, "capped": capped, "engine_failures": failures, "maps": finished}


# ---------------------------------------------------------------- one scan, all runs (a worker)
def export_tiny_sam(out_dir: Path) -> tuple[Path, Path]:
    """The tests' tiny SAM-format pair (tests/_annot_fixtures.py: official I/O names, masks are
    discs around the positive points minus discs around the negative ones, in SAM's 1024 frame),
    with the same logits computed cheaper (the tests' graph costs 60 ms a call on one core):
    the nearest positive and nearest negative point per cell once instead of per radius
    (max_p (r - d_p) = r - min_p d_p; identical whenever a positive point is given, which the
    simulator always does), and the full-size ``masks`` output resized straight from the 256²
    logits instead of through 1024² (annotate's engine rebuilds masks from ``low_res_masks``)."""
    import torch
    import torch.nn.functional as Fn

    import _annot_fixtures as F

    enc_p, _ = F.export_tiny_sam(out_dir)

    class Dec(torch.nn.Module):
        def forward(self, image_embeddings, point_coords, point_labels, mask_input,
                    has_mask_input, orig_im_size):
            g = torch.arange(256, dtype=torch.float32) * 4.0 + 2.0  # cell centres, 1024 frame
            pc, lab = point_coords[0] + 0.5, point_labels[0]
            d2 = (g[None, None, :] - pc[:, 0, None, None]) ** 2 + (g[None, :, None] - pc[:, 1, None, None]) ** 2
            big = 1e12
            dpos = torch.sqrt((d2 + big * (lab != 1).float()[:, None, None]).min(0).values)
            dneg = torch.sqrt((d2 + big * (lab != 0).float()[:, None, None]).min(0).values)
            cut = torch.clamp(dneg - F.NEG_RADIUS, max=1e4)  # no negative point: no cut
            low = torch.stack([torch.minimum(r - dpos, cut) / 4.0 for r in F.RADII])[None]
            low = low + 1e-6 * (image_embeddings.mean() + has_mask_input * mask_input.mean())
            iou = torch.tensor(F.IOUS)[None] + F.FEEDBACK_IOU * has_mask_input
            hw = orig_im_size.to(torch.int64)
            return Fn.interpolate(low, size=(hw[0], hw[1]), mode="bilinear"), iou, low

    dec_p = Path(out_dir) / "tiny_decoder_lowres.onnx"
    args = (torch.randn(1, 256, 64, 64), torch.rand(1, 3, 2) * 500, torch.tensor([[1.0, 0.0, -1.0]]),
            torch.zeros(1, 1, 256, 256), torch.zeros(1), torch.tensor([480.0, 640.0]))
    torch.onnx.export(Dec(), args, str(dec_p), dynamo=False, opset_version=17,
                      input_names=["image_embeddings", "point_coords", "point_labels",
                                   "mask_input", "has_mask_input", "orig_im_size"],
                      output_names=["masks", "iou_predictions", "low_res_masks"],
                      dynamic_axes={"point_coords": {1: "n"}, "point_labels": {1: "n"}})
    return enc_p, dec_p


def make_engines(specs: list[tuple[str, str | None, str | None]], threads: int = 1):
    # one thread each by default: the scans run in parallel processes
    out = []
    for name, e, d in specs:
        if e == "installed":
            from annotate.engines.factory import installed_engine

            out.append((name, installed_engine(d, threads=threads)))
        else:
            out.append((name, make_engine(Path(e) if e else None, Path(d) if d else None,
                                          threads=threads, default=False)))
    return out


def confusion(sd: ScanData, maps: dict[str, np.ndarray]) -> np.ndarray:
    return scan_confusion(Truth({v: sd.px[v]["gt"] for v in sd.views},
                                {v: sd.px[v]["valid"] for v in sd.views}), maps)


def bench_scan(job) -> dict:
    scan_dir, specs, modes, budgets, opts = job
    sd = ScanData(Path(scan_dir))
    out = {"scan": sd.scan.scan_id, "views": sd.views, "gt_source": sd.gt_source, "impl": sd.impl,
           "prelabels": {k: {"miou": scan_miou(sd, m), "conf": confusion(sd, m),
                             "coverage": float(np.mean([(m[v] != IGNORE)[sd.px[v]["valid"]].mean()
                                                        for v in sd.views]))}
                         for k, m in sd.prelabels.items()},
           "runs": {}}
    for ename, engine in make_engines(specs, opts["threads"]):
        t0 = time.perf_counter()
        embs = {v: engine.encode(sd.px[v]["rgb"]) for v in sd.views}
        out.setdefault("encode_s", {})[ename] = round(time.perf_counter() - t0, 1)
        for mode in modes:
            for pre in ([*sd.prelabels, "none"] if mode in ("d", "e") else [None]):
                if mode == "d" and pre == "none":
                    continue  # d without pre-labels is c
                t0 = time.perf_counter()
                r = run_scan(sd, engine, embs, mode, budgets + (0,), pre, target=max(opts["thresholds"]),
                             thresholds=opts["thresholds"], order=opts["order"])
                r["conf"] = confusion(sd, r.pop("maps"))
                r["seconds"] = time.perf_counter() - t0
                out["runs"][(ename, mode, pre)] = r
                print(f"[{sd.scan.scan_id}] {ename} {mode}{'/' + pre if pre else ''}: "
                      + ", ".join(f"NoC@{round(t * 100)} {r['noc'][t]}" for t in opts["thresholds"])
                      + f", clicks {r['clicks']}, mIoU end {r['miou']:.3f}, "
                      + ", ".join(f"@{b} {v:.3f}" for b, v in sorted(r["snapshots"].items()))
                      + f", order {r['order']}, {r['seconds']:.0f} s", flush=True)
    return out


# ---------------------------------------------------------------- the table
def engine_specs(names: list[str], args, tmp: Path) -> list[tuple[str, str | None, str | None]]:
    out = []
    for name in names:
        if name == "model":  # the model `hcdata models get` installed (what annotate uses by default)
            from hcdata.models import installed, models_root

            m = installed(args.model)
            if m is None:
                raise SystemExit(f"bench: model {args.model!r} is not installed in {models_root()} "
                                 f"(`hcdata models get {args.model}`), or pass --engines classical,sam")
            out.append((f"{args.model} (installed, ONNX)", "installed", args.model))
        elif name == "classical":
            out.append(("classical (GrabCut)", None, None))
        elif name == "sam":
            if args.encoder:
                out.append((f"SAM ONNX ({Path(args.encoder).name})", str(args.encoder), str(args.decoder)))
            else:
                enc, dec = export_tiny_sam(tmp / "tiny_sam")
                out.append(("tiny SAM-format ONNX (tests' disc model)", str(enc), str(dec)))
        else:
            raise SystemExit(f"bench: unknown engine {name!r} (model, classical, sam)")
    return out


def miou_of(conf: np.ndarray) -> dict[str, float]:
    out = {}
    for c in np.flatnonzero(conf.sum(1)):
        union = conf[c].sum() + conf[:, c].sum() - conf[c, c]
        out[CLASS_NAMES[c]] = round(float(conf[c, c] / union), 3)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=6)
    ap.add_argument("--seed", type=int, default=11, help="hcdata synth seed (tests use 0, 4, 7)")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--engines", default=None, help="model (the installed --model; the default when "
                    "installed, else classical,sam), classical, sam (the tiny disc model, or "
                    "--encoder/--decoder)")
    ap.add_argument("--model", default="mobile-sam", help="installed model for --engines model")
    ap.add_argument("--renders", type=Path, help="label these rendered scans (with a gt_labels pass, "
                    "e.g. other people's) instead of synthetic humans")
    ap.add_argument("--thresholds", default="0.85,0.9,0.95", help="IoU targets (the annotator stops "
                    "each class at the highest)")
    ap.add_argument("--order", default="select", choices=("select", "cover"),
                    help="view order: select_views order, or the view the labels so far reach least")
    ap.add_argument("--threads", type=int, default=1, help="onnxruntime threads per worker")
    ap.add_argument("--encoder", type=Path, help="a real SAM encoder .onnx (else the tiny model)")
    ap.add_argument("--decoder", type=Path)
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--budgets", default="5,10,20")
    ap.add_argument("--workers", type=int, default=2, help="scans in parallel (processes)")
    ap.add_argument("--work", type=Path, help="keep scans and renders here (default: a temp dir)")
    ap.add_argument("--json", type=Path, help="write all numbers here")
    args = ap.parse_args()
    if bool(args.encoder) != bool(args.decoder):
        raise SystemExit("bench: --encoder and --decoder go together")
    for p in (args.encoder, args.decoder):
        if p is not None and not p.is_file():
            raise SystemExit(f"bench: {p}: no such file")
    modes = [m for m in args.modes.split(",") if m]
    if set(modes) - set(MODES):
        raise SystemExit(f"bench: modes are {MODES}")
    budgets = tuple(int(b) for b in args.budgets.split(","))
    if args.engines is None:
        from hcdata.models import installed

        args.engines = "model" if installed(args.model) is not None else "classical,sam"
        if args.engines != "model":
            print(f"model {args.model!r} not installed (hcdata models get {args.model}): "
                  "engines classical,sam")
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        work = args.work or tmp / "work"
        t0 = time.perf_counter()
        if args.renders:
            from hcdata.renders import list_scans

            dirs = list_scans(args.renders)[: args.scans]
        else:
            dirs = prepare(work, args.scans, args.seed, args.size)
        specs = engine_specs(args.engines.split(","), args, tmp)
        print(f"{len(dirs)} scans ready in {time.perf_counter() - t0:.1f} s", flush=True)
        opts = {"thresholds": tuple(float(t) for t in args.thresholds.split(",")), "order": args.order,
                "threads": args.threads}
        jobs = [(str(d), specs, modes, budgets, opts) for d in dirs]
        if args.workers > 1:
            import multiprocessing as mp

            with mp.get_context("spawn").Pool(min(args.workers, len(jobs))) as pool:
                scans = pool.map(bench_scan, jobs)
        else:
            scans = [bench_scan(j) for j in jobs]
    report(scans, specs, modes, budgets, args, opts["thresholds"])
    print(f"\ntotal {time.perf_counter() - t_all:.0f} s wall on {platform.node()} "
          f"({os.cpu_count()} cores, {platform.machine()}), --workers {args.workers}")


def report(scans: list[dict], specs, modes, budgets, args, thresholds=(0.85, 0.90)) -> None:
    print(f"views per scan: {scans[0]['views']}; ground truth: {scans[0]['gt_source']}; "
          f"propagation (c-e): {scans[0]['impl']}; view order: {args.order}")
    print("\npre-label sources against ground truth (8 views per scan, scan pixels):")
    sources = [k for k in scans[0]["prelabels"] if all(k in s["prelabels"] for s in scans)]
    for src in sources:
        mi = [s["prelabels"][src]["miou"] for s in scans]
        cov = np.mean([s["prelabels"][src]["coverage"] for s in scans])
        print(f"  {src}: mIoU {np.mean(mi):.3f} (per scan {', '.join(f'{m:.2f}' for m in mi)}), "
              f"coverage {cov:.2f}")
        print("    pooled per class:", miou_of(sum(s["prelabels"][src]["conf"] for s in scans)))
    table = {}
    for ename, _e, _d in specs:
        enc = [s.get("encode_s", {}).get(ename) for s in scans]
        print(f"\n{ename}: encoder {np.mean([e for e in enc if e is not None]):.1f} s per scan (8 views)")
        rows = []
        for mode in modes:
            for pre in ([*sources, "none"] if mode in ("d", "e") else [None]):
                if (ename, mode, pre) not in scans[0]["runs"]:
                    continue
                runs = [s["runs"][(ename, mode, pre)] for s in scans]
                impl = IMPL.get(mode) or IMPL[scans[0]["impl"]][mode]
                snaps = {b: [r["snapshots"][b] for r in runs] for b in (0,) + budgets}
                rows.append({
                    "mode": mode, "prelabel": pre, "implementation": impl,
                    "noc": {t: float(np.mean([r["noc"][t] for r in runs])) for t in thresholds},
                    "clicks": float(np.mean([r["clicks"] for r in runs])),
                    "miou_end": float(np.mean([r["miou"] for r in runs])),
                    "capped": int(sum(r["capped"] for r in runs)),
                    "engine_failures": int(sum(r["engine_failures"] for r in runs)),
                    "miou_at": {b: float(np.mean(v)) for b, v in snaps.items()},
                    "miou_at_per_scan": snaps,
                    "noc_per_scan": {t: [r["noc"][t] for r in runs] for t in thresholds},
                    "order": [r["order"] for r in runs],
                    "seconds": round(sum(r["seconds"] for r in runs), 1)})
        table[ename] = rows
        print_table(ename, rows, budgets, thresholds)
    if args.json:
        from hcdata.format import atomic_write_json

        atomic_write_json(args.json, {"scans": [s["scan"] for s in scans], "table": table,
                                      "args": {k: str(v) for k, v in vars(args).items()}})


def print_table(ename: str, rows: list[dict], budgets, thresholds=(0.85, 0.90)) -> None:
    base = next((r for r in rows if r["mode"] == "a0"), None) or next((r for r in rows if r["mode"] == "a"), None)
    t0 = thresholds[0]
    print(f"\nengine: {ename}")
    head = ["mode"] + [f"NoC@{round(t * 100)}" for t in thresholds] + [f"NoC@{round(t0 * 100)} / {base['mode'] if base else 'a'}",
                                                                       "mIoU end", "capped classes"]
    head += [f"mIoU@{b}" for b in (0,) + tuple(budgets)] + ["CPU s"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        ratio = f"{r['noc'][t0] / base['noc'][t0]:.2f}" if base and base["noc"][t0] else "-"
        name = r["mode"] + (f" ({r['prelabel']} pre-labels)" if r["prelabel"] else "")
        cells = [name] + [f"{r['noc'][t]:.0f}" for t in thresholds] + [ratio, f"{r['miou_end']:.3f}",
                                                                      str(r["capped"])]
        cells += [f"{r['miou_at'][b]:.3f}" for b in (0,) + tuple(budgets)]
        print("| " + " | ".join(cells + [f"{r['seconds']:.0f}"]) + " |")
    for r in rows:
        name = r["mode"] + (f"/{r['prelabel']}" if r["prelabel"] else "")
        per = "; ".join(f"@{b}: " + ", ".join(f"{x:.2f}" for x in v) for b, v in r["miou_at_per_scan"].items())
        print(f"  {name}: NoC@{round(t0 * 100)} per scan {r['noc_per_scan'][t0]}; scan mIoU {per}")
        if r["engine_failures"]:
            print(f"  {name}: the engine raised on {r['engine_failures']} clicks (mask kept, click counted)")
    for r in rows:
        if not r["prelabel"] or r["mode"] == "e":
            print(f"  {r['mode']}: {r['implementation']}")


if __name__ == "__main__":
    main()
