"""SMPL / SMPL-X from the user's model files: loading, linear blend skinning, fitted params.

Our own ~150 lines of numpy instead of a dependency (docs/body.md says why). The model file
keys are the official ones: v_template, f, shapedirs (V×3×S), posedirs (V×3×P), J_regressor
(J×V, dense or scipy sparse), weights (V×J), kintree_table (2×J) and, for SMPL-X,
hands_componentsl/r + hands_meanl/r. 24 joints = SMPL, 55 = SMPL-X.
"""
from __future__ import annotations

import json
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import safe_pickle
from .body import Body, BodyError, aim_joints
from hcdata.classes import CLASS_ID

SMPL_JOINTS = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist",
)
_FINGERS = [f"{f}{i}" for f in ("index", "middle", "pinky", "ring", "thumb") for i in (1, 2, 3)]
SMPLX_JOINTS = SMPL_JOINTS + ("jaw", "left_eye", "right_eye") + tuple(
    f"left_{f}" for f in _FINGERS) + tuple(f"right_{f}" for f in _FINGERS)
SMPL_JOINTS = SMPL_JOINTS + ("left_hand", "right_hand")
_BODY_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19]
SMPL_PARENTS = np.array(_BODY_PARENTS + [20, 21])
SMPLX_PARENTS = np.array(_BODY_PARENTS + [15, 15, 15] + [
    w if i % 3 == 0 else base + i - 1 for w, base in ((20, 25), (21, 40)) for i in range(15)])

# Joint -> Sapiens part for argmax-skinning-weight labels. A joint's weights cover the segment
# it rotates: left_hip moves the thigh, left_knee the shin, left_shoulder the upper arm ...
_JOINT_PART = {
    "pelvis": "Torso", "spine1": "Torso", "spine2": "Torso", "spine3": "Torso",
    "left_collar": "Torso", "right_collar": "Torso", "neck": "Face_Neck", "head": "Face_Neck",
    "jaw": "Face_Neck", "left_eye": "Face_Neck", "right_eye": "Face_Neck",
    "left_hip": "Left_Upper_Leg", "right_hip": "Right_Upper_Leg",
    "left_knee": "Left_Lower_Leg", "right_knee": "Right_Lower_Leg",
    "left_ankle": "Left_Foot", "right_ankle": "Right_Foot",
    "left_foot": "Left_Foot", "right_foot": "Right_Foot",
    "left_shoulder": "Left_Upper_Arm", "right_shoulder": "Right_Upper_Arm",
    "left_elbow": "Left_Lower_Arm", "right_elbow": "Right_Lower_Arm",
    "left_wrist": "Left_Hand", "right_wrist": "Right_Hand",
    "left_hand": "Left_Hand", "right_hand": "Right_Hand",
}


def joint_part(name: str) -> int:
    if name in _JOINT_PART:
        return CLASS_ID[_JOINT_PART[name]]
    return CLASS_ID["Left_Hand" if name.startswith("left_") else "Right_Hand"]  # fingers


JOINT_TO_PART = {
    "smpl": np.array([joint_part(n) for n in SMPL_JOINTS], np.uint8),
    "smplx": np.array([joint_part(n) for n in SMPLX_JOINTS], np.uint8),
}
_REQUIRED = ("v_template", "f", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table")
_OPTIONAL = ("hands_componentsl", "hands_componentsr", "hands_meanl", "hands_meanr")


def rodrigues(aa: np.ndarray) -> np.ndarray:
    """N×3 axis-angle -> N×3×3 rotation matrices."""
    aa = np.asarray(aa, np.float64).reshape(-1, 3)
    theta = np.linalg.norm(aa, axis=1, keepdims=True)
    k = aa / np.maximum(theta, 1e-12)
    K = np.zeros((len(aa), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(theta)[:, :, None], np.cos(theta)[:, :, None]
    return np.eye(3) + s * K + (1 - c) * K @ K


def _read_npz(path: Path) -> dict:
    """Only the arrays we need; object arrays (a few official npz have some) go through safe_pickle."""
    import io

    out = {}
    try:
        with zipfile.ZipFile(path) as z:
            names = {n[:-4] if n.endswith(".npy") else n: n for n in z.namelist()}
            for key in _REQUIRED + _OPTIONAL:
                if key not in names:
                    continue
                bio = io.BytesIO(z.read(names[key]))
                try:
                    out[key] = np.lib.format.read_array(bio, allow_pickle=False)
                except ValueError:  # an object array: its payload is a pickle
                    bio.seek(0)
                    major, _ = np.lib.format.read_magic(bio)
                    (np.lib.format.read_array_header_1_0 if major == 1 else
                     np.lib.format.read_array_header_2_0)(bio)
                    out[key] = np.asarray(safe_pickle._convert(safe_pickle.SafeUnpickler(bio, path).load()))
    except safe_pickle.UnsafePickleError as e:
        raise BodyError(path, str(e).split(": ", 1)[-1]) from None
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise BodyError(path, f"unreadable model npz ({type(e).__name__}: {e})") from None
    return out


@dataclass
class BodyModel:
    kind: str  # 'smpl' | 'smplx'
    v_template: np.ndarray  # V×3
    faces: np.ndarray  # F×3
    shapedirs: np.ndarray  # V×3×S (SMPL-X: shape then expression columns)
    posedirs: np.ndarray  # V×3×P, P = 9·(J−1)
    J_regressor: np.ndarray  # J×V dense
    weights: np.ndarray  # V×J
    parents: np.ndarray  # J, parents[0] = −1
    hands_components: tuple[np.ndarray, np.ndarray] | None = None  # (45×45 left, right)
    hands_mean: tuple[np.ndarray, np.ndarray] | None = None
    path: Path | None = None

    @property
    def n_joints(self) -> int:
        return len(self.parents)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return SMPL_JOINTS if self.kind == "smpl" else SMPLX_JOINTS

    @classmethod
    def load(cls, path: str | Path) -> "BodyModel":
        path = Path(path)
        if not path.is_file():
            raise BodyError(path, "body model file not found")
        if path.suffix.lower() == ".npz":
            d = _read_npz(path)
        elif path.suffix.lower() == ".pkl":
            try:
                d = safe_pickle.load(path)
            except safe_pickle.UnsafePickleError as e:
                raise BodyError(path, str(e).split(": ", 1)[-1]) from None
            except (pickle.UnpicklingError, EOFError, ValueError, OSError) as e:
                raise BodyError(path, f"unreadable model pickle ({type(e).__name__}: {e})") from None
            if not isinstance(d, dict):
                raise BodyError(path, f"model pickle holds {type(d).__name__}, not a dict")
        else:
            raise BodyError(path, "body model must be .npz or .pkl")
        missing = [k for k in _REQUIRED if k not in d]
        if missing:
            raise BodyError(path, f"not an SMPL/SMPL-X model file: missing {', '.join(missing)}")
        arr = {k: np.asarray(d[k]) for k in _REQUIRED + _OPTIONAL if k in d}
        parents = arr["kintree_table"][0].astype(np.int64)
        parents[0] = -1  # stored as uint32 max
        J = len(parents)
        kind = {24: "smpl", 55: "smplx"}.get(J)
        if kind is None:
            raise BodyError(path, f"{J} joints: only SMPL (24) and SMPL-X (55) are supported")
        sd = arr["shapedirs"].astype(np.float64)
        sd = sd[:, :, None] if sd.ndim == 2 else sd
        pd = arr["posedirs"].astype(np.float64)
        V = len(arr["v_template"])
        pd = pd.reshape(V, 3, -1)
        if pd.shape[2] != 9 * (J - 1) or arr["weights"].shape != (V, J):
            raise BodyError(path, "inconsistent model arrays (posedirs / weights shapes)")
        hc = hm = None
        if kind == "smplx" and "hands_componentsl" in arr:
            hc = (arr["hands_componentsl"].astype(np.float64), arr["hands_componentsr"].astype(np.float64))
            hm = (arr["hands_meanl"].astype(np.float64).ravel(), arr["hands_meanr"].astype(np.float64).ravel())
        return cls(kind=kind, v_template=arr["v_template"].astype(np.float64),
                   faces=arr["f"].astype(np.int64), shapedirs=sd, posedirs=pd,
                   J_regressor=np.asarray(arr["J_regressor"], np.float64),
                   weights=arr["weights"].astype(np.float64), parents=parents,
                   hands_components=hc, hands_mean=hm, path=path)

    def part_labels(self) -> np.ndarray:
        """Per-vertex Sapiens class: the part of the joint with the largest skinning weight."""
        return JOINT_TO_PART[self.kind][np.argmax(self.weights, axis=1)]

    def forward(self, betas=None, pose=None, expression=None) -> tuple[np.ndarray, np.ndarray]:
        """LBS. ``pose``: J×3 axis-angle (root first, the model's joint order). -> (V×3, J×3)."""
        S = self.shapedirs.shape[2]
        n_shape, expr_start = (S, S) if self.kind == "smpl" else (
            (10, 10) if S < 400 else (300, 300))  # smplx: 10+10 or 300+100 columns
        coeffs = np.zeros(S)
        if betas is not None:
            b = np.asarray(betas, np.float64).ravel()[:n_shape]
            coeffs[:len(b)] = b
        if expression is not None and self.kind == "smplx":
            e = np.asarray(expression, np.float64).ravel()[:S - expr_start]
            coeffs[expr_start:expr_start + len(e)] = e
        v_shaped = self.v_template + self.shapedirs @ coeffs
        Jt = self.J_regressor @ v_shaped
        pose = np.zeros((self.n_joints, 3)) if pose is None else np.asarray(pose, np.float64).reshape(-1, 3)
        if len(pose) != self.n_joints:
            raise ValueError(f"pose has {len(pose)} joints, model has {self.n_joints}")
        R = rodrigues(pose)
        feat = (R[1:] - np.eye(3)).reshape(-1)
        v_posed = v_shaped + self.posedirs @ feat
        # Forward kinematics: G_j = G_parent · [R_j | J_j − J_parent].
        G = np.zeros((self.n_joints, 4, 4))
        for j in range(self.n_joints):
            L = np.eye(4)
            L[:3, :3] = R[j]
            p = self.parents[j]
            L[:3, 3] = Jt[j] - (Jt[p] if p >= 0 else 0.0)
            G[j] = L if p < 0 else G[p] @ L
        joints = G[:, :3, 3].copy()
        # Remove the rest-pose joint location so G maps rest-space points.
        G[:, :3, 3] -= np.einsum("jab,jb->ja", G[:, :3, :3], Jt)
        T = np.einsum("vj,jab->vab", self.weights, G)
        verts = np.einsum("vab,vb->va", T[:, :3, :3], v_posed) + T[:, :3, 3]
        return verts, joints


# ----------------------------------------------------------------------------- fitted params

def load_params(path: str | Path) -> dict[str, np.ndarray]:
    """A fit file (.pkl THuman, .json 2K2K, .npz) -> dict of float arrays (+ 'gender' str)."""
    path = Path(path)
    suf = path.suffix.lower()
    try:
        if suf == ".pkl":
            raw = safe_pickle.load(path)
        elif suf == ".json":
            raw = json.loads(path.read_text())
        elif suf == ".npz":
            with np.load(path, allow_pickle=False) as z:
                raw = {k: z[k] for k in z.files}
        else:
            raise BodyError(path, "body params must be .pkl, .json or .npz")
    except safe_pickle.UnsafePickleError as e:
        raise BodyError(path, str(e).split(": ", 1)[-1]) from None
    except (ValueError, OSError, EOFError, KeyError) as e:
        raise BodyError(path, f"unreadable body params ({type(e).__name__}: {e})") from None
    if isinstance(raw, list) and raw and isinstance(raw[0], dict):
        raw = raw[0]  # some fitters write a one-person list
    if not isinstance(raw, dict):
        raise BodyError(path, f"body params hold {type(raw).__name__}, not a dict")
    out = {}
    for k, v in raw.items():
        if k == "gender":
            out[k] = str(np.asarray(v).ravel()[0] if np.ndim(v) else v).lower()
            continue
        try:
            out[k] = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            if k in PARAM_SIZES:  # ragged lists, strings where numbers belong
                raise BodyError(path, f"{k} is not a numeric array (ragged or non-numeric values)") from None
            continue  # strings / metadata we do not use
    if not any(k in out for k in ("betas", "body_pose", "global_orient")):
        raise BodyError(path, f"no SMPL/SMPL-X parameters in the file (keys: {', '.join(sorted(raw))})")
    check_params(out, path)
    return out


# Accepted value counts per parameter (hands: 45 axis-angle or up to 45 PCA coefficients).
PARAM_SIZES = {"global_orient": {3}, "body_pose": {63, 69}, "transl": {3}, "translation": {3},
               "scale": {1}, "jaw_pose": {3}, "leye_pose": {3}, "reye_pose": {3},
               "left_hand_pose": set(range(1, 46)), "right_hand_pose": set(range(1, 46)),
               "betas": set(range(1, 301)), "expression": set(range(1, 101))}
MAX_ABS_SHAPE = 20.0  # betas / expression are in standard deviations: real fits stay within +-5


def check_params(p: dict, path) -> None:
    """Shapes and values of fitted params; BodyError naming the file and the parameter."""
    for k, allowed in PARAM_SIZES.items():
        if k not in p:
            continue
        v = p[k]
        if v.size not in allowed:
            want = sorted(allowed)
            want = f"{want[0]}..{want[-1]}" if len(want) > 3 else " or ".join(map(str, want))
            raise BodyError(path, f"{k} has {v.size} values, expected {want}")
        if not np.isfinite(v).all():
            raise BodyError(path, f"{k} holds NaN/Inf")
    if "scale" in p and not p["scale"].ravel()[0] > 0:
        raise BodyError(path, f"scale must be > 0, got {p['scale'].ravel()[0]:g}")
    for k in ("betas", "expression"):
        if k in p and np.abs(p[k]).max(initial=0) > MAX_ABS_SHAPE:
            raise BodyError(path, f"{k} reach {np.abs(p[k]).max():g} standard deviations "
                                  f"(more than {MAX_ABS_SHAPE:g}: not a body fit)")


def params_kind(p: dict) -> str:
    bp = p.get("body_pose")
    if bp is not None and bp.size == 69:
        return "smpl"
    if any(k in p for k in ("jaw_pose", "expression", "left_hand_pose", "leye_pose")):
        return "smplx"
    return "smplx" if bp is None or bp.size == 63 else "smpl"


_MODEL_NAMES = {
    "smplx": ["SMPLX_{G}.npz", "SMPLX_{G}.pkl", "smplx/SMPLX_{G}.npz", "smplx/SMPLX_{G}.pkl"],
    "smpl": ["SMPL_{G}.pkl", "SMPL_{G}.npz", "smpl/SMPL_{G}.pkl", "smpl/SMPL_{G}.npz",
             "basicmodel_{g1}_lbs_10_207_0_v1.1.0.pkl", "basicModel_{g1}_lbs_10_207_0_v1.0.0.pkl",
             "smpl/basicmodel_{g1}_lbs_10_207_0_v1.1.0.pkl"],
}


def find_model_file(model_dir: Path, kind: str, gender: str = "neutral") -> Path:
    """The model file for kind/gender in the user's folder (official names, smplx-package layout)."""
    short = {"neutral": "neutral", "male": "m", "female": "f"}
    tried = []
    for g in [gender] + [x for x in ("neutral", "male", "female") if x != gender]:
        for pat in _MODEL_NAMES[kind]:
            name = pat.format(G=g.upper(), g1=short[g])
            for cand in (model_dir / name, model_dir / name.replace(g.upper(), g.capitalize())):
                tried.append(cand.name)
                if cand.is_file():
                    return cand
    raise BodyError(model_dir, f"no {kind.upper()} model file for gender {gender!r} (looked for "
                               f"{', '.join(dict.fromkeys(tried[:6]))}, ...)")


def full_pose(model: BodyModel, p: dict, flat_hand_mean: bool = False) -> np.ndarray:
    """Fitted params -> J×3 axis-angle in the model's joint order (hands PCA or full, by shape)."""
    pose = np.zeros((model.n_joints, 3))
    if "global_orient" in p:
        pose[0] = p["global_orient"].ravel()[:3]
    if "body_pose" in p:
        bp = p["body_pose"].ravel()
        n = 21 if model.kind == "smplx" else 23
        if bp.size not in (63, 69):
            raise ValueError(f"body_pose has {bp.size} values; expected 63 (SMPL-X) or 69 (SMPL)")
        pose[1:1 + min(n, bp.size // 3)] = bp[:3 * min(n, bp.size // 3)].reshape(-1, 3)
    if model.kind == "smplx":
        for k, j in (("jaw_pose", 22), ("leye_pose", 23), ("reye_pose", 24)):
            if k in p:
                pose[j] = p[k].ravel()[:3]
        for side, key, start in ((0, "left_hand_pose", 25), (1, "right_hand_pose", 40)):
            hp = p[key].ravel() if key in p else np.zeros(45)
            if hp.size != 45:  # PCA coefficients (THuman2.0: 12)
                if model.hands_components is None:
                    raise ValueError(f"{key} has {hp.size} PCA values but the model has no hand components")
                hp = hp @ model.hands_components[side][:hp.size]
            if model.hands_mean is not None and not flat_hand_mean:
                hp = hp + model.hands_mean[side]
            pose[start:start + 15] = hp.reshape(15, 3)
    return pose


def body_from_params(params_path: Path, model_dir: Path, kind_hint: str | None = None,
                     gender: str | None = None, flat_hand_mean: bool = False) -> Body:
    """Evaluate a fit: v = (LBS(params) + transl) · scale + translation (THuman's convention)."""
    p = load_params(params_path)
    kind = kind_hint if kind_hint in ("smpl", "smplx") else params_kind(p)
    if gender is None:
        gender = p.get("gender")
        if gender not in ("male", "female", "neutral"):
            # THuman2.0's 12-D PCA hands were fitted with the male model; 2.1 is neutral.
            hp = p.get("left_hand_pose")
            gender = "male" if hp is not None and hp.size == 12 else "neutral"
    model = load_model_cached(find_model_file(Path(model_dir), kind, gender))
    try:
        verts, joints = model.forward(p.get("betas"), full_pose(model, p, flat_hand_mean),
                                      p.get("expression"))
    except ValueError as e:
        raise BodyError(params_path, str(e)) from None
    shift = p["transl"].ravel()[:3] if "transl" in p else 0.0
    scale = float(np.asarray(p["scale"]).ravel()[0]) if "scale" in p else 1.0
    trans = p["translation"].ravel()[:3] if "translation" in p else 0.0
    f = lambda x: (x + shift) * scale + trans  # noqa: E731
    verts, joints = f(verts), f(joints)
    if not np.isfinite(verts).all():
        raise BodyError(params_path, "body vertices are NaN/Inf (bad params)")
    topo = {6890: "smpl", 10475: "smplx"}.get(len(verts))
    j = {f"skel_{n}": joints[i] for i, n in enumerate(model.joint_names)}
    # Aim joints from the shared vertex groups when the topology is the official one.
    j.update(aim_joints(verts, topo) if topo else {
        "pelvis": joints[0], "chest": joints[9], "neck": joints[12], "head": joints[15]})
    return Body(kind=model.kind, vertices=verts, faces=model.faces.copy(), parts=model.part_labels(),
                joints=j, topology=topo or model.kind, source=Path(params_path),
                info={"model": str(model.path), "gender": gender, "scale": scale})


_CACHE: dict[Path, BodyModel] = {}


def load_model_cached(path: Path) -> BodyModel:
    path = Path(path).resolve()
    if path not in _CACHE:
        _CACHE[path] = BodyModel.load(path)
    return _CACHE[path]
