"""Click -> mask latency over HTTP vs the bare decoder call; encoder time per view.

    .venv/bin/python bench/bench_annotate.py [--clicks 40] [--size 512] [--no-encoder]

Two decoders: the tests' tiny SAM-shaped model, and SAM ViT-B's real prompt encoder + mask
decoder (random weights: segment-anything's ``sam_model_registry["vit_b"](checkpoint=None)``,
exported with ``SamOnnxModel`` exactly like its scripts/export_onnx_model.py). The ViT-B image
encoder is timed in torch (exporting and running a 360 MB ONNX graph is not worth it on 2 cores;
onnxruntime is usually no slower than torch on CPU). Goal: server overhead <= 5 ms per click.
"""
from __future__ import annotations

import argparse
import http.client
import json
import statistics
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
import _annot_fixtures as F  # noqa: E402

from annotate.engines import OnnxSamEngine  # noqa: E402
from annotate.web.server import serve_background  # noqa: E402
from annotate.session import Annotation  # noqa: E402


def import_segment_anything():
    """segment_anything imports torchvision for its predictor's resize only; stub it if absent
    (no torchvision wheel matches the CPU torch here, see REFERENCE.md §7)."""
    try:
        import torchvision  # noqa: F401
    except ImportError:
        def _absent(*_a, **_k):
            raise RuntimeError("torchvision stub (bench only)")
        names = ("torchvision", "torchvision.transforms", "torchvision.transforms.functional",
                 "torchvision.ops", "torchvision.ops.boxes")
        mods = {n: types.ModuleType(n) for n in names}
        for n in ("resize", "to_pil_image"):
            setattr(mods["torchvision.transforms.functional"], n, _absent)
        for n in ("batched_nms", "box_area"):
            setattr(mods["torchvision.ops.boxes"], n, _absent)
        for n, m in mods.items():  # make the stubs a package tree
            m.__path__ = []
            if "." in n:
                parent, child = n.rsplit(".", 1)
                setattr(mods[parent], child, m)
        sys.modules.update(mods)
    import segment_anything
    from segment_anything.utils.onnx import SamOnnxModel
    return segment_anything, SamOnnxModel


def export_vit_b_decoder(path: Path):
    import torch

    sa, SamOnnxModel = import_segment_anything()
    torch.manual_seed(0)
    sam = sa.sam_model_registry["vit_b"](checkpoint=None).eval()
    model = SamOnnxModel(sam, return_single_mask=False)
    emb = sam.prompt_encoder.image_embedding_size
    dummy = (torch.randn(1, 256, *emb), torch.randint(0, 1024, (1, 5, 2), dtype=torch.float),
             torch.randint(0, 4, (1, 5), dtype=torch.float), torch.randn(1, 1, 4 * emb[0], 4 * emb[1]),
             torch.tensor([1.0]), torch.tensor([1500.0, 2250.0]))
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model, dummy, str(path), dynamo=False, opset_version=17,
                          do_constant_folding=True,
                          input_names=["image_embeddings", "point_coords", "point_labels",
                                       "mask_input", "has_mask_input", "orig_im_size"],
                          output_names=["masks", "iou_predictions", "low_res_masks"],
                          dynamic_axes={"point_coords": {1: "num_points"},
                                        "point_labels": {1: "num_points"}})
    return sam


def time_vit_b_encoder(sam, runs: int = 2) -> list[float]:
    import torch

    x = torch.randn(1, 3, 1024, 1024)
    out = []
    with torch.inference_mode():
        for _ in range(runs):
            t0 = time.perf_counter()
            sam.image_encoder(x)
            out.append(time.perf_counter() - t0)
    return out


def bench_decoder(name: str, enc, dec: Path | None, scan: Path, clicks: int, lift: bool = False,
                  pace: float = 0.05, negative: bool = False) -> dict:
    """``enc``: an encoder path (with ``dec``) or an engine. ``lift``: clicks lift their mask into
    the other views (the UI default) instead of only the clicked view. ``negative``: each timed
    click is a negative one on the mask of an untimed positive click before it (a negative click
    also asks the decoder for the segment it removes, docs/annotate.md)."""
    engine = enc if dec is None else OnnxSamEngine(enc, dec)
    ann = Annotation(scan, engine, resume=False)
    view = ann.views[0]
    t0 = time.perf_counter()
    emb = ann.embedding(view)
    enc_s = time.perf_counter() - t0
    alpha = ann.pixels(view)["alpha"]
    ys, xs = np.nonzero(alpha)
    rng = np.random.default_rng(0)
    pick = rng.choice(len(xs), clicks, replace=False)
    pts = [(float(xs[i]) + 0.5, float(ys[i]) + 0.5) for i in pick]

    # Bare decoder: the session.run call alone, with the inputs a one-point click makes.
    feeds = []
    for x, y in pts:
        c = engine.to_model_coords(emb, [[x, y]]).astype(np.float32)
        feeds.append({"image_embeddings": emb.arrays["image_embeddings"],
                      "point_coords": np.concatenate([c, np.zeros((1, 2), np.float32)])[None],
                      "point_labels": np.array([[1, -1]], np.float32),
                      "mask_input": np.zeros((1, 1, 256, 256), np.float32),
                      "has_mask_input": np.zeros(1, np.float32),
                      "orig_im_size": np.array(emb.size, np.float32)})
    for f in feeds[:3]:
        engine.dec.run(None, f)
    bare = []
    for f in feeds:
        t0 = time.perf_counter()
        engine.dec.run(None, f)
        bare.append(time.perf_counter() - t0)
    predict = []
    for x, y in pts:
        t0 = time.perf_counter()
        engine.predict(emb, [[x, y]], [1], None, alpha)
        predict.append(time.perf_counter() - t0)

    srv, _t = serve_background(ann, 0, encode=False)
    port = srv.server_address[1]
    conn = http.client.HTTPConnection("127.0.0.1", port)
    hdr = {"Host": f"127.0.0.1:{port}", "Content-Type": "application/json"}

    def post(path, body):
        conn.request("POST", f"/api/scan/{ann.scan.scan_id}{path}", json.dumps(body), hdr)
        r = conn.getresponse()
        data = r.read()
        assert r.status == 200, data[:200]
        timing = dict(kv.split(";dur=") for kv in r.getheader("Server-Timing").split(", "))
        return data, float(timing["decode"]) / 1e3

    http_s, overhead, nbytes = [], [], 0
    seq = pts[:3] + pts
    for i, (x, y) in enumerate(seq):
        body = {"x": x, "y": y, "positive": not negative, "class": 1, "propagate": False, "lift": lift}
        if negative:  # untimed: the positive click whose mask the negative one cuts
            px, py = seq[i - 1]
            post(f"/view/{view}/click", dict(body, x=px, y=py, positive=True))
            time.sleep(pace)
        t0 = time.perf_counter()
        data, dec_s = post(f"/view/{view}/click", body)
        dt = time.perf_counter() - t0
        post("/undo", {})  # untimed: the next click starts a fresh one-point prompt again
        if negative:
            post("/undo", {})
        time.sleep(pace)  # human pace: the autosave after each reply is done before the next click
        if i >= 3:
            http_s.append(dt)
            overhead.append(dt - dec_s)  # round trip minus this click's own decoder time
        nbytes = len(data)
    srv.shutdown()
    srv.server_close()
    ann.close()
    med = statistics.median
    return {"name": name, "encode_s": enc_s, "bare_ms": 1e3 * med(bare),
            "predict_ms": 1e3 * med(predict), "http_ms": 1e3 * med(http_s),
            "http_p90_ms": 1e3 * float(np.percentile(http_s, 90)),
            "http_p95_ms": 1e3 * float(np.percentile(http_s, 95)), "reply_kb": nbytes / 1024,
            "overhead_ms": 1e3 * med(overhead),
            "overhead_p90_ms": 1e3 * float(np.percentile(overhead, 90))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clicks", type=int, default=40)
    ap.add_argument("--size", type=int, default=512, help="view side in pixels")
    ap.add_argument("--no-encoder", action="store_true", help="skip timing ViT-B's encoder")
    ap.add_argument("--model", default="mobile-sam", help="installed model (hcdata models) to time "
                    "end to end; 'none' skips it")
    ap.add_argument("--no-vit-b", action="store_true", help="skip the random-weight ViT-B decoder")
    ap.add_argument("--pace", type=float, default=0.05, help="seconds between a reply and the next "
                    "click (the background writer composes the lifted views meanwhile)")
    args = ap.parse_args()
    import torch

    print(f"torch threads {torch.get_num_threads()}, view {args.size}², {args.clicks} clicks")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scan = F.make_toy_scan(tmp / "renders", size=args.size, azimuths=(0, 90))
        enc, dec = F.export_tiny_sam(tmp / "tiny")
        rows = [bench_decoder("tiny decoder", enc, dec, scan, args.clicks)]
        sam = None
        if not args.no_vit_b:
            t0 = time.perf_counter()
            sam = export_vit_b_decoder(tmp / "vit_b_decoder.onnx")
            print(f"exported SAM ViT-B decoder (random weights) in {time.perf_counter() - t0:.1f} s")
            rows.append(bench_decoder("SAM ViT-B decoder", enc, tmp / "vit_b_decoder.onnx", scan, args.clicks))
        real = None
        if args.model != "none":
            from annotate.engines.factory import installed_engine

            real = installed_engine(args.model, required=False)
            if real is None:
                print(f"model {args.model!r} not installed (hcdata models get {args.model}): its rows skipped")
            else:
                rows.append(bench_decoder(args.model, real, None, scan, args.clicks))
                rows.append(bench_decoder(args.model + " lift", real, None, scan, args.clicks, lift=True,
                                          pace=args.pace))
                rows.append(bench_decoder(args.model + " negative", real, None, scan, args.clicks,
                                          pace=args.pace, negative=True))
        print(f"{'decoder':18s} {'bare ms':>8s} {'predict':>8s} {'HTTP ms':>8s} {'HTTP p95':>8s} "
              f"{'HTTP/bare':>9s} {'overhead':>9s} {'ovh p90':>8s} {'reply KB':>9s} {'encode s':>8s}")
        for r in rows:
            print(f"{r['name']:18s} {r['bare_ms']:8.2f} {r['predict_ms']:8.2f} {r['http_ms']:8.2f} "
                  f"{r['http_p95_ms']:8.2f} {r['http_ms'] / r['bare_ms']:9.2f} {r['overhead_ms']:9.2f} "
                  f"{r['overhead_p90_ms']:8.2f} {r['reply_kb']:9.1f} {r['encode_s']:8.2f}")
        if real is not None:
            p95 = max(r["http_p95_ms"] for r in rows if r["name"].startswith(args.model))
            print(f"{args.model}: click -> mask round trip p95 {p95:.0f} ms at {args.size}² "
                  f"({'meets' if p95 <= 300 else 'MISSES'} the 300 ms goal)")
        print("bare = onnxruntime session.run alone; predict = engine.predict (+ mask postprocessing);\n"
              "HTTP = POST click -> reply with the composed label map; overhead = HTTP round trip "
              "minus that click's own decoder time (Server-Timing), median")
        worst = max(r["overhead_ms"] for r in rows)
        print(f"server overhead per click: {worst:.2f} ms "
              f"({'meets' if worst <= 5 else 'MISSES'} the 5 ms goal)")
        if not args.no_encoder and sam is not None:
            ts = time_vit_b_encoder(sam)
            print("SAM ViT-B image encoder (torch, 1024², random weights): "
                  + ", ".join(f"{t:.2f} s" for t in ts) + " per view (first includes warm-up)")


if __name__ == "__main__":
    main()
