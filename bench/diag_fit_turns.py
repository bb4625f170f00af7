"""Diagnose `hcdata fit` under turns, scales and offsets of a scan: bare bodies (nothing worn,
untextured) turned about the vertical axis every --step degrees (and --random extra draws of
turn, scale and offset), observed once (render, detect, triangulate: cached under --work), then
fitted; per fit the scan-to-body distance, the fitted-vs-true surface distance and the keypoint
residual per limb after each fitter stage (FitResult.trace) are printed.

    python bench/diag_fit_turns.py --work /tmp/diag                     # synth s1 a_pose + SMPL template
    python bench/diag_fit_turns.py --bodies synth:2:walking --step 90 --set kp_iters=300
    python bench/diag_fit_turns.py --scan ../shared/devdata/rp_carla_rigged_001/rp_carla_rigged_001.obj

Bodies: ``synth:SEED:POSE`` (hcdata.synth human SEED·1000, posed by hcdata.fit.synth_poses, its
true body as the scan), ``template:NAME`` (tests/data/body/NAME.obj: the SMPL-topology T-pose
meshes). --scan fits a real scan (its own mesh, turned the same way; no true body, so the surface
column is the scan-to-body distance only). Not a test: numbers for docs/body.md.
"""
from __future__ import annotations

import argparse
import os
import pickle
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("PYGLET_HEADLESS", "1")


def _turn(v: np.ndarray, deg: float, scale: float, offset) -> np.ndarray:
    a = np.radians(deg)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    c = (v.min(0) + v.max(0)) / 2
    return (v - c) @ R.T * scale + c + np.asarray(offset)


def body_mesh(spec: str):
    """(vertices, faces) of a bare body spec (module doc)."""
    kind, _, rest = spec.partition(":")
    if kind == "synth":
        from hcdata.fit.synth_poses import pose_human
        from hcdata.synth import make_human

        seed, pose = rest.split(":")
        h = pose_human(make_human(int(seed) * 1000), pose)
        return np.asarray(h["body_vertices"], float), np.asarray(h["faces"], np.int64)
    if kind == "template":
        from hcdata.body import read_obj_vertices_faces

        v, f = read_obj_vertices_faces(ROOT / "tests" / "data" / "body" / f"{rest}.obj")
        return np.asarray(v, float), np.asarray(f, np.int64)
    raise SystemExit(f"body {spec!r}: synth:SEED:POSE or template:NAME")


def cases(args) -> list[tuple[str, str, float, float, list]]:
    """(case id, body spec, turn deg, scale, offset)."""
    out = []
    specs = [f"scan:{args.scan}"] if args.scan else args.bodies.split(",")
    for spec in specs:
        tag = spec.replace(":", "_").replace("/", "_")[-40:]
        for deg in np.arange(0, 360, args.step):
            out.append((f"{tag}_t{int(deg):03d}", spec, float(deg), 1.0, [0, 0, 0]))
        rng = np.random.default_rng(args.seed)
        for i in range(args.random):
            deg, s = float(rng.uniform(-180, 180)), float(np.exp(rng.uniform(np.log(0.3), np.log(3))))
            out.append((f"{tag}_r{i}", spec, deg, s, rng.uniform(-2, 2, 3).tolist()))
    return out


def observe(work: Path, case, opts):
    """The cached Observed of one case (hcdata.fit.run.observe_scan) and the true surface."""
    from hcdata.fit import run
    from hcdata.scans import discover_scans
    from hcdata.synth.humans import _obj_text

    cid, spec, deg, s, off = case
    cache = work / "obs" / f"{cid}.pkl"
    if cache.is_file():
        return pickle.loads(cache.read_bytes())
    d = work / "scans" / cid
    d.mkdir(parents=True, exist_ok=True)
    if spec.startswith("scan:"):
        src = Path(spec[5:])
        import trimesh

        m = trimesh.load(src, force="mesh", process=False)
        m.vertices = _turn(np.asarray(m.vertices), deg, s, off)
        m.export(d / "scan.obj")
        true = None
    else:
        v, f = body_mesh(spec)
        v = _turn(v, deg, s, off)
        (d / "scan.obj").write_text(_obj_text(v, f))
        true = (v, f)
    (src,) = [x for x in discover_scans(work / "scans") if x.scan_id == cid]
    try:
        obs = run.observe_scan(src, opts)
        err = None
    except run.Refused as e:
        obs, err = None, e.args[0]
    if true is not None:
        true = (run_norm(obs, true[0]) if obs else None, true[1])
    out = (obs, err, true)
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_bytes(pickle.dumps(out))
    return out


def run_norm(obs, v):
    M = obs.norm.matrix
    return v @ M[:3, :3].T + M[:3, 3]


def limb_line(kp_error_mm: dict) -> str:
    """The limbs (hcdata/fit/verdict.py) whose worst keypoint is >= 40 mm off, worst first, short names."""
    from hcdata.fit.verdict import limb_errors

    short = lambda n: n.replace("left ", "L ").replace("right ", "R ")  # noqa: E731
    return " ".join(f"{short(k)}={v:.0f}" for k, v in limb_errors(kp_error_mm) if v >= 40) or "all < 40"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bodies", default="synth:1:a_pose,template:human_man")
    ap.add_argument("--scan", type=Path, default=None, help="a real scan mesh instead of --bodies")
    ap.add_argument("--step", type=float, default=45.0)
    ap.add_argument("--random", type=int, default=0, help="extra random turn/scale/offset draws per body")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, required=True, help="cache folder (scans, observations)")
    ap.add_argument("--model", default="anny")
    ap.add_argument("--only", default="", help="comma list of case ids to fit")
    ap.add_argument("--set", action="append", default=[], help="FitConfig override key=value")
    ap.add_argument("--trace", action="store_true", help="per-limb residuals after every stage")
    args = ap.parse_args()

    import torch

    from bench_fit import surface_distance

    torch.set_num_threads(1)  # as `hcdata fit`'s workers (hcdata/fit/run.py _worker_init)

    from hcdata.fit import run
    from hcdata.fit.fitter import FitConfig

    cfg = FitConfig()
    for kv in args.set:
        k, v = kv.split("=")
        old = getattr(cfg, k)
        setattr(cfg, k, type(old)(v) if not isinstance(old, tuple) else tuple(float(x) for x in v.split("/")))
    opts = run.FitOptions(model=args.model, fit=cfg)
    print(f"{'case':<28} {'scan->body med/p95 mm':>22} {'surface mm':>10} {'kp med mm':>9} {'s':>5}  limbs off (mm)")
    rows = []
    for case in cases(args):
        cid = case[0]
        if args.only and cid not in args.only.split(","):
            continue
        obs, err, true = observe(args.work, case, opts)
        if obs is None:
            print(f"{cid:<28} refused before the fit: {err}")
            continue
        t0 = time.perf_counter()
        rep, v = run.fit_observed(obs, opts)
        sec = time.perf_counter() - t0
        mm = 1750.0 / float(np.ptp(v[:, 1]))
        sd = float("nan")
        if true is not None and true[0] is not None:
            model = run.load_model(opts)
            sd = surface_distance(true[0], true[1], v, model.faces) * mm
        d = rep["scan_to_body_mm_at_1_75m"]
        flag = " REFUSED" if rep["misaligned"] else ""
        kp_med = rep["keypoint_residual_mm_at_1_75m"]
        print(f"{cid:<28} {d['median']:>10.1f} {d['p95']:>10.1f} {sd:>10.1f} {kp_med:>9.1f} "
              f"{sec:>5.1f}  {limb_line(rep['keypoint_error_mm_at_1_75m'])}{flag}", flush=True)
        if args.trace:
            for st in rep.get("stages", []):
                print(f"    {st['stage']:<30} loss {st['loss']:.5f}  kp median {st['keypoint_median_mm']} mm, "
                      f"worst {st['worst']}")
        if rep.get("refusal"):
            print(f"    {rep['refusal']}")
        rows.append((cid, d["median"], d["p95"], sd, sec, rep["misaligned"]))
    if rows:
        a = np.array([r[1:5] for r in rows], float)
        print(f"{'ALL':<28} {np.nanmean(a[:, 0]):>10.1f} {np.nanmean(a[:, 1]):>10.1f} {np.nanmean(a[:, 2]):>10.1f} "
              f"{'':>9} {np.mean(a[:, 3]):>5.1f}  surface max {np.nanmax(a[:, 2]):.1f}; "
              f"{sum(r[5] for r in rows)} of {len(rows)} refused")


if __name__ == "__main__":
    main()
