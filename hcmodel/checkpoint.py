"""Checkpoints: atomic writes, keep-last-k, auto-resume, RNG capture — loadable with weights_only.

A checkpoint is a plain dict of tensors / numbers / strings / lists (``torch.load(path,
weights_only=True)`` reads it): ``model`` (state dict, frozen DINO excluded), ``optimizer``,
``scheduler``, ``step``, ``samples_seen`` (the sampler position), ``rng`` (per rank: python,
numpy, torch, cuda states as tensors), ``config`` (YAML text), ``format``/``version``.
Files: ``<run>/checkpoints/step_00001234.pt``, written to a temp name in the same folder,
fsynced and renamed, so a crash never leaves a half-written file under a real name.
"""
from __future__ import annotations

import os
import random
import re
import tempfile
from pathlib import Path

import numpy as np
import torch
import yaml

FORMAT = "hcmodel-checkpoint"
VERSION = 1
_NAME = re.compile(r"^step_(\d{8})\.pt$")


# ----------------------------------------------------------------------------------- RNG
def rng_state() -> dict[str, torch.Tensor | list]:
    """Python, numpy, torch (and CUDA) RNG states, as tensors."""
    version, mt, gauss = random.getstate()
    np_name, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()
    assert np_name == "MT19937"
    out = {
        "python": torch.tensor([version, *mt], dtype=torch.int64),
        "python_gauss": torch.tensor([0.0 if gauss is None else gauss, float(gauss is not None)],
                                     dtype=torch.float64),
        "numpy": torch.from_numpy(np_keys.astype(np.int64)),
        "numpy_extra": torch.tensor([np_pos, np_has_gauss], dtype=torch.int64),
        "numpy_gauss": torch.tensor([np_gauss], dtype=torch.float64),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["cuda"] = list(torch.cuda.get_rng_state_all())
    return out


def set_rng_state(s: dict) -> None:
    py = s["python"].tolist()
    g = s["python_gauss"].tolist()
    random.setstate((int(py[0]), tuple(int(v) for v in py[1:]), g[0] if g[1] else None))
    extra = s["numpy_extra"].tolist()
    np.random.set_state(("MT19937", s["numpy"].numpy().astype(np.uint32), int(extra[0]),
                         int(extra[1]), float(s["numpy_gauss"][0])))
    torch.set_rng_state(s["torch"].cpu())
    if "cuda" in s and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([t.cpu() for t in s["cuda"]])


# ----------------------------------------------------------------------------------- files
def checkpoint_dir(run_dir: str | os.PathLike) -> Path:
    return Path(run_dir) / "checkpoints"


def list_checkpoints(run_dir: str | os.PathLike) -> list[Path]:
    """Checkpoints of a run (or a checkpoints folder), oldest first."""
    d = Path(run_dir)
    if (d / "checkpoints").is_dir():
        d = d / "checkpoints"
    if not d.is_dir():
        return []
    return sorted((p for p in d.iterdir() if _NAME.match(p.name)), key=lambda p: p.name)


def latest_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    ckpts = list_checkpoints(run_dir)
    return ckpts[-1] if ckpts else None


def atomic_torch_save(obj, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        from hcdata.format import honour_umask
        honour_umask(fd)  # mkstemp makes 0600; runs are shared like datasets
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    try:  # make the rename durable
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def save_checkpoint(run_dir, step: int, state: dict, keep: int = 3) -> Path:
    """Write ``state`` (+ format/version/step) as step_<step>.pt; delete all but the last ``keep``."""
    path = checkpoint_dir(run_dir) / f"step_{step:08d}.pt"
    atomic_torch_save({"format": FORMAT, "version": VERSION, "step": int(step), **state}, path)
    if keep > 0:
        for old in list_checkpoints(run_dir)[:-keep]:
            old.unlink(missing_ok=True)
    return path


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file."""


def load_checkpoint(path: str | os.PathLike, map_location="cpu") -> dict:
    try:
        ck = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint") from None
    except Exception as e:  # truncated / damaged zip, or a pickle weights_only refuses
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"{path}: unreadable checkpoint ({type(e).__name__}: {first[:200]})") from None
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an hcmodel checkpoint")
    if ck.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {ck.get('version')} (reader is v{VERSION})")
    return ck


def nonfinite_tensors(state: dict) -> list[str]:
    """Names of floating-point tensors of a state dict holding NaN or Inf."""
    return [k for k, v in state.items()
            if isinstance(v, torch.Tensor) and v.is_floating_point() and not torch.isfinite(v).all()]


def load_latest_usable(run_dir, map_location="cpu", log=print) -> tuple[Path | None, dict | None]:
    """The newest checkpoint of a run that loads and holds finite weights, saying which older one
    it fell back to and why each newer one was passed over; (None, None) when there is none."""
    passed = []
    for path in reversed(list_checkpoints(run_dir)):
        try:
            ck = load_checkpoint(path, map_location)
            bad = nonfinite_tensors(ck.get("model", {}))
            if bad:
                raise CheckpointError(f"{path}: {len(bad)} non-finite parameter tensors (e.g. {bad[0]})")
        except CheckpointError as e:
            log(f"WARNING: {e}: skipped")
            passed.append(path)
            continue
        if passed:
            log(f"WARNING: falling back to {path} (newer {', '.join(p.name for p in passed)} unusable)")
        return path, ck
    if passed:
        raise CheckpointError(f"{checkpoint_dir(run_dir)}: no usable checkpoint "
                              f"({len(passed)} found, none loads); use --no-resume to start over")
    return None, None


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """A checkpoint file, or the latest one of a run folder."""
    p = Path(path)
    if p.is_dir():
        latest = latest_checkpoint(p)
        if latest is None:
            raise FileNotFoundError(f"{p}: no checkpoints (step_*.pt) found")
        return latest
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such checkpoint")
    return p


def config_from_checkpoint(ck: dict, overrides: list[str] = ()):
    """The run's Config (from the embedded YAML) with ``key=value`` overrides on top."""
    from .config import load_config
    with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False) as f:
        f.write(ck["config"])
        tmp = f.name
    try:
        return load_config(tmp, list(overrides))
    finally:
        os.unlink(tmp)


def load_model(path: str | os.PathLike, overrides: list[str] = (), device="cpu"):
    """(model in eval mode, config, checkpoint dict) from a checkpoint file or run folder.

    Overrides apply on top of the saved config, e.g. ``model.dino_weights=/path`` when the
    DINO file moved (DINO weights are not stored in checkpoints: they are frozen, public).
    """
    from .network import HumanCrafter
    p = resolve_checkpoint(path)
    ck = load_checkpoint(p)
    cfg = config_from_checkpoint(ck, overrides)
    model = HumanCrafter(cfg)
    model.load_state_dict(ck["model"])
    return model.to(device).eval(), cfg, ck


def config_text(cfg) -> str:
    from .config import config_to_dict
    return yaml.safe_dump(config_to_dict(cfg), sort_keys=False)
