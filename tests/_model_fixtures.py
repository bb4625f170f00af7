"""A tiny SAM-shaped PyTorch model (segment-anything's modules, small encoder) for exporter tests,
and a local HTTP server with Range support (optionally cutting the body short) for the downloader."""
from __future__ import annotations

import http.server
import threading

import numpy as np


def tiny_sam(seed: int = 0):
    """(eval Sam, SamOnnxModel): a one-block ViT encoder (dim 32) and a one-layer two-way
    decoder, with the official I/O sizes (1024² input, 256×64×64 embeddings, 256² low-res masks)."""
    import torch

    from hcdata.models.shim import stand_ins

    with stand_ins():
        from segment_anything.modeling import (ImageEncoderViT, MaskDecoder, PromptEncoder, Sam,
                                               TwoWayTransformer)
        from segment_anything.utils.onnx import SamOnnxModel
    torch.manual_seed(seed)
    enc = ImageEncoderViT(img_size=1024, patch_size=16, embed_dim=32, depth=1, num_heads=1,
                          out_chans=256, window_size=8, global_attn_indexes=())
    pe = PromptEncoder(embed_dim=256, image_embedding_size=(64, 64), input_image_size=(1024, 1024),
                       mask_in_chans=16)
    md = MaskDecoder(num_multimask_outputs=3, transformer=TwoWayTransformer(
        depth=1, embedding_dim=256, mlp_dim=64, num_heads=8), transformer_dim=256,
        iou_head_depth=2, iou_head_hidden_dim=32)
    sam = Sam(enc, pe, md, pixel_mean=[123.675, 116.28, 103.53], pixel_std=[58.395, 57.12, 57.375])
    return sam.eval(), SamOnnxModel


def photo_like(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A smooth colour field with a bright disc: structure for the encoder to see."""
    import cv2

    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.random((6, 6, 3)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    yy, xx = np.mgrid[:h, :w]
    img[(yy - h / 2) ** 2 + (xx - w / 2) ** 2 < (min(h, w) / 4) ** 2] = (0.9, 0.8, 0.2)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


class RangeServer:
    """Serves ``data`` at /file on 127.0.0.1 with Range support; ``cut`` bytes: the first full
    GET sends only that many bytes (then closes), as a dropped connection does."""

    def __init__(self, data: bytes, cut: int | None = None):
        self.data, self.cut, self.ranges = data, cut, []
        outer = self

        class H(http.server.BaseHTTPRequestHandler):
            def log_message(self, *a):
                pass

            def do_GET(self):
                rng = self.headers.get("Range")
                outer.ranges.append(rng)
                start = int(rng.split("=")[1].split("-")[0]) if rng else 0
                body = outer.data[start:]
                self.send_response(206 if rng else 200)
                self.send_header("Content-Length", str(len(body)))
                if rng:
                    self.send_header("Content-Range", f"bytes {start}-{len(outer.data) - 1}/{len(outer.data)}")
                self.end_headers()
                if outer.cut is not None and not rng:
                    self.wfile.write(body[:outer.cut])
                    self.wfile.flush()
                    self.connection.shutdown(2)
                    return
                self.wfile.write(body)

        self.srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), H)
        self.url = f"http://127.0.0.1:{self.srv.server_address[1]}/file"
        self.thread = threading.Thread(target=self.srv.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *a):
        self.srv.shutdown()
        self.srv.server_close()
