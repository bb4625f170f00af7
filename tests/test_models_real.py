"""The real MobileSAM, where `hcdata models get mobile-sam` installed it (never downloaded here).

Skipped, saying so, when it is not installed in the user's models folder (conftest.REAL_MODELS_DIR:
$HCDATA_MODELS_DIR or $XDG_CACHE_HOME/hcdata/models as it was before the tests hid it).
"""
from __future__ import annotations

import numpy as np
import pytest

from conftest import REAL_MODELS_DIR
from hcdata.models import installed, verify


def _model():
    m = installed("mobile-sam", REAL_MODELS_DIR)
    if m is None:
        pytest.skip(f"MobileSAM not installed in {REAL_MODELS_DIR} (`hcdata models get mobile-sam` "
                    "installs it); the real-model test is skipped")
    return m


def test_installed_mobile_sam_segments_a_photo():
    from annotate.engines import OnnxSamEngine
    from hcdata.models.export import sample_images

    m = _model()
    assert m.manifest["sources"]["checkpoint"]["sha256"] == \
        "6dbb90523a35330fedd7f1d3dfc66f995213d81b29a5ca8108dbcdd4e37d6c2f"
    assert verify(m) == []
    eng = OnnxSamEngine(m.encoder, m.decoder, threads=2)
    assert eng.family == "sam"
    _name, img = sample_images()[0]  # Grace Hopper's portrait, 600×512
    emb = eng.encode(img)
    assert emb.arrays["image_embeddings"].shape == (1, 256, 64, 64)
    # a click on the face: a mask that holds the click, is a sizeable region (the face or the
    # person), not the whole image
    pred = eng.predict(emb, [[256.5, 150.5]], [1])
    m0 = pred.mask(pred.best)
    assert m0[150, 256]
    assert 0.05 < m0.mean() < 0.9
    # the IoU head ranks it: the chosen candidate's predicted IoU is high
    assert pred.scores[pred.best] > 0.7


def test_installed_mobile_sam_labels_the_toy_scan_through_the_session(tmp_path):
    """The scan-level annotator (annotate/simulate/oracle.py) with the real model on the tests'
    textured toy scan, 4 views at 128², no prior: a per-image tool gets every sphere; the tool's
    defaults (masks lifted, here through depth: the toy has no face_id pass) never undo into a
    worse scan. Measured when written: 1.0 and 0.79 after 15 clicks."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    import _annot_fixtures as F
    from test_simulate_session import toy_truth

    from annotate.engines import OnnxSamEngine
    from annotate.session import Annotation
    from annotate.simulate import simulate_session

    m = _model()
    curves = {}
    for name, kw in (("per-image", {"propagate": False}), ("defaults", {})):
        scan = F.make_toy_scan(tmp_path / name, size=128, textured=True)
        ann = Annotation(scan, OnnxSamEngine(m.encoder, m.decoder, threads=2), autosave=False,
                         prior=False, resume=False)
        curves[name] = simulate_session(ann, toy_truth(ann), target=0.95, cap=15, click_kwargs=kw).curve
    assert curves["per-image"][-1] >= 0.9
    assert curves["defaults"][-1] >= 0.6
    assert all(b >= a for c in curves.values() for a, b in zip(c, c[1:]))
