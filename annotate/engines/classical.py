"""The no-weights fallback: OpenCV GrabCut seeded by the clicks, restricted to the scan mask."""
from __future__ import annotations

import cv2
import numpy as np

from .base import LOW_RES, Embedding, Engine, Prediction


class ClassicalEngine(Engine):
    """No SAM weights: OpenCV GrabCut seeded by the same points, restricted to the scan mask.

    GrabCut needs a foreground colour model, which one click cannot give: the pixels within
    ``COLOR_TOL`` (CIELAB) of a positive seed's colour and connected to it start as probable
    foreground, the rest of the scan mask as probable background, seeds as sure labels.
    Candidates: (0) GrabCut's foreground parts that touch a positive seed, (1) the seeds' colour
    region alone, (2) all of GrabCut's foreground.
    """

    name = "classical (OpenCV GrabCut, no SAM)"
    family = "classical"
    SEED_RADIUS = 3
    ITERATIONS = 3
    COLOR_TOL = 18.0
    RNG_SEED = 12345

    @property
    def model_hash(self) -> str:
        return f"classical-grabcut-opencv{cv2.__version__}"

    def encode(self, image: np.ndarray) -> Embedding:
        self.encode_calls += 1
        lab = cv2.cvtColor(image.astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB)
        return Embedding({"image": np.ascontiguousarray(image), "lab": lab},
                         tuple(image.shape[:2]), tuple(image.shape[:2]))

    def predict(self, emb, coords, labels, mask_input=None, region=None, box=None) -> Prediction:
        h, w = emb.size
        region = np.ones((h, w), bool) if region is None else region.astype(bool)
        coords = np.asarray(coords, np.float64).reshape(-1, 2)
        labels = np.asarray(labels).reshape(-1)
        self.decode_calls += 1
        out = np.zeros((3, h, w), bool)
        empty = Prediction(out, np.zeros(3), np.zeros((3, LOW_RES, LOW_RES), np.float32), 0)
        ys, xs = np.nonzero(region)
        if not len(ys):
            return empty
        # Work inside the scan's bounding box: GrabCut's cost is per pixel.
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        reg = region[y0:y1, x0:x1]
        inside = reg
        if box is not None:  # like SAM's box prompt: the object lies inside, GrabCut's rect mode
            yy, xx = np.mgrid[y0:y1, x0:x1] + 0.5
            inside = reg & (xx >= box[0]) & (xx <= box[2]) & (yy >= box[1]) & (yy <= box[3])
        img = emb.arrays["image"][y0:y1, x0:x1]
        lab = emb.arrays["lab"][y0:y1, x0:x1]
        pos_seed = np.zeros(reg.shape, np.uint8)
        neg_seed = np.zeros(reg.shape, np.uint8)
        colours = []
        for (x, y), lb in zip(coords, labels):
            c = (int(np.floor(x)) - x0, int(np.floor(y)) - y0)
            cv2.circle(pos_seed if lb > 0 else neg_seed, c, self.SEED_RADIUS, 1, -1)
            if lb > 0 and 0 <= c[0] < reg.shape[1] and 0 <= c[1] < reg.shape[0]:
                colours.append(lab[max(c[1] - 2, 0):c[1] + 3, max(c[0] - 2, 0):c[0] + 3]
                               .reshape(-1, 3).mean(0))
        pos = pos_seed.astype(bool) & inside
        neg = neg_seed.astype(bool)
        if not pos.any() and (box is None or not inside.any()):
            return empty
        if colours and pos.any():
            dist = np.min([np.linalg.norm(lab - c, axis=-1) for c in colours], axis=0)
            near = (dist < self.COLOR_TOL) & inside & ~neg
            colour = self._touching(near | pos, pos) & ~neg  # negative seeds are sure background
        else:  # a box alone: everything inside it may be the object
            colour = inside & ~neg
        gc = np.where(reg, cv2.GC_PR_BGD, cv2.GC_BGD).astype(np.uint8)
        gc[colour] = cv2.GC_PR_FGD
        gc[pos] = cv2.GC_FGD
        gc[neg | ~inside] = cv2.GC_BGD
        fg = colour
        is_fg = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
        # GrabCut needs samples of both models: when negative clicks cover every positive seed
        # (or nothing is background) the seeds alone decide.
        if is_fg.any() and not is_fg.all():
            bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
            # GrabCut seeds its colour models with k-means on OpenCV's per-thread RNG, which
            # every call advances: without a fixed seed equal calls give different masks.
            cv2.setRNGSeed(self.RNG_SEED)
            cv2.grabCut(np.ascontiguousarray(img[..., ::-1]), gc, None, bgd, fgd,
                        self.ITERATIONS, cv2.GC_INIT_WITH_MASK)
            fg = ((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)) & inside
        for k, m in enumerate((self._touching(fg, pos), colour, fg)):
            out[k, y0:y1, x0:x1] = m
        return Prediction(out, np.zeros(3), np.zeros((3, LOW_RES, LOW_RES), np.float32), 0)

    @staticmethod
    def _touching(mask: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        """The connected parts of ``mask`` that contain a seed pixel (all of it if none do)."""
        _n, comp = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
        ids = np.unique(comp[seeds & mask])
        ids = ids[ids > 0]
        return np.isin(comp, ids) if ids.size else mask
