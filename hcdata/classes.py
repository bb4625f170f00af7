"""The 28 Sapiens body-part classes (official order) and their palette.

Left/Right are the subject's own. Label maps store class ids as uint8; IGNORE (255) marks
pixels without a label.
"""
from __future__ import annotations

import numpy as np

CLASS_NAMES: tuple[str, ...] = (
    "Background", "Apparel", "Face_Neck", "Hair", "Left_Foot", "Left_Hand", "Left_Lower_Arm",
    "Left_Lower_Leg", "Left_Shoe", "Left_Sock", "Left_Upper_Arm", "Left_Upper_Leg",
    "Lower_Clothing", "Right_Foot", "Right_Hand", "Right_Lower_Arm", "Right_Lower_Leg",
    "Right_Shoe", "Right_Sock", "Right_Upper_Arm", "Right_Upper_Leg", "Torso", "Upper_Clothing",
    "Lower_Lip", "Upper_Lip", "Lower_Teeth", "Upper_Teeth", "Tongue",
)
NUM_CLASSES = len(CLASS_NAMES)
IGNORE = 255
CLASS_ID = {name: i for i, name in enumerate(CLASS_NAMES)}

PALETTE = np.array(
    [
        (50, 50, 50), (255, 218, 0), (128, 200, 255), (255, 0, 109), (189, 0, 204), (255, 0, 218),
        (0, 160, 204), (0, 255, 145), (204, 0, 131), (182, 0, 255), (255, 109, 0), (0, 255, 255),
        (72, 0, 255), (204, 131, 0), (255, 0, 0), (72, 255, 0), (189, 204, 0), (182, 255, 0),
        (102, 0, 204), (32, 72, 204), (0, 145, 255), (14, 204, 0), (0, 128, 72), (235, 205, 119),
        (115, 227, 112), (157, 113, 143), (132, 93, 50), (82, 21, 114),
    ],
    dtype=np.uint8,
)


def _flip_table() -> np.ndarray:
    table = np.arange(256, dtype=np.uint8)
    for i, name in enumerate(CLASS_NAMES):
        if name.startswith("Left_"):
            j = CLASS_ID["Right_" + name[len("Left_"):]]
            table[i], table[j] = j, i
    return table


# Class-id map for a horizontally mirrored image (Left_X <-> Right_X).
FLIP_LR = _flip_table()


def colorize(labels: np.ndarray) -> np.ndarray:
    """H×W class ids -> H×W×3 uint8 palette image; IGNORE pixels are black."""
    lut = np.zeros((256, 3), np.uint8)
    lut[:NUM_CLASSES] = PALETTE
    return lut[labels]


def body_prior_labels(mask: np.ndarray, parts: np.ndarray, prior: np.ndarray | None = None) -> np.ndarray:
    """Pre-labels: Background (0) outside the scan mask; inside it the garment-aware ``prior``
    pass when the scan has one (clothing, hair and shoes decided per triangle at render time,
    docs/prelabel.md), else the body part class under the pixel; IGNORE where neither says."""
    lab = np.full(parts.shape, IGNORE, np.uint8)
    lab[~mask] = 0
    src = parts if prior is None else prior
    inside = mask & (src < NUM_CLASSES)
    lab[inside] = src[inside]
    return lab
