"""Training / evaluation samples from packed shards (hcdata.shards), resized per stage.

One training sample is one scan with
  inputs   k_v views from ``data.input_tiers`` (``input_policy``: random | spread),
  targets  ``num_targets`` novel views from ``data.target_tiers`` (inputs excluded by default),
           then ``num_label_views`` slots filled with the scan's labelled views (CE term); slots
           the scan cannot fill (few or no labels) get other novel views with all-255 labels,
           so every sample has the same shape and still feeds the render losses.
Resizing on load (stage resolution != stored resolution): area averaging for images, alpha and
normals, nearest ("nearest-exact", centre-aligned) for labels and depth; K is scaled by the size
ratio (x row by W'/W, y row by H'/H), exact for the +0.5 pixel-centre convention because area
resizing maps pixel edges linearly.

Randomness: the sampler yields ``(index, epoch)`` keys and a sample's views come from
``np.random.default_rng([seed, epoch, index])``: no state in workers, so a resumed run draws
exactly the views an uninterrupted one would, whatever the number of workers.
"""
from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset, DistributedSampler

from hcdata.classes import IGNORE

from .cameras import unproject_depth
from .config import Config

PRIOR_PASS = {"none": None, "normal": "body_normal", "depth": "body_depth", "coords": "body_depth"}


def check_data_config(cfg: Config) -> None:
    d = cfg.data
    if d.input_policy not in ("random", "spread"):
        raise ValueError(f"data.input_policy must be random|spread, got {d.input_policy!r}")
    if d.normal_space not in ("camera", "world"):
        raise ValueError(f"data.normal_space must be camera|world, got {d.normal_space!r}")
    if d.k_v < 1 or d.num_targets < 0 or d.num_label_views < 0 or d.num_targets + d.num_label_views < 1:
        raise ValueError("need data.k_v >= 1 and at least one target view")


# ----------------------------------------------------------------------------------- resizing
def resize_images(x: torch.Tensor, size: int) -> torch.Tensor:
    """[n,C,H,W] float -> [n,C,size,size], area averaging (identity when already that size)."""
    if x.shape[-2:] == (size, size):
        return x
    return F.interpolate(x, size=(size, size), mode="area")


def resize_nearest(x: torch.Tensor, size: int) -> torch.Tensor:
    """[n,(C,)H,W] labels / depth -> nearest-exact (pixel-centre aligned) resize."""
    if x.shape[-2:] == (size, size):
        return x
    squeeze = x.dim() == 3
    y = x[:, None] if squeeze else x
    dtype = y.dtype
    y = F.interpolate(y.float(), size=(size, size), mode="nearest-exact").to(dtype)
    return y[:, 0] if squeeze else y


def scale_intrinsics(K: torch.Tensor, old_hw: tuple[int, int], new_hw: tuple[int, int]) -> torch.Tensor:
    """K for an image resized from old_hw to new_hw (pixel edges map linearly)."""
    K = K.clone()
    K[..., 0, :] *= new_hw[1] / old_hw[1]
    K[..., 1, :] *= new_hw[0] / old_hw[0]
    return K


# ----------------------------------------------------------------------------------- views
def tier_views(tiers: Sequence[str], wanted: Sequence[str]) -> list[int]:
    return [i for i, t in enumerate(tiers) if t in wanted]


def choose_inputs(rng: np.random.Generator, tiers: Sequence[str], cfg: Config) -> list[int]:
    d = cfg.data
    cands = tier_views(tiers, d.input_tiers)
    if len(cands) < d.k_v:
        raise ValueError(f"need {d.k_v} input views from tiers {d.input_tiers}, scan has {len(cands)}")
    if d.input_policy == "random":
        return [int(i) for i in rng.choice(cands, d.k_v, replace=False)]
    # spread: one tier, a random start azimuth, the others evenly spaced around the ring
    tier = d.input_tiers[int(rng.integers(len(d.input_tiers)))]
    ring = tier_views(tiers, [tier])
    if len(ring) < d.k_v:
        ring = cands
    start = int(rng.integers(len(ring)))
    return [ring[(start + round(j * len(ring) / d.k_v)) % len(ring)] for j in range(d.k_v)]


def choose_targets(rng: np.random.Generator, tiers: Sequence[str], inputs: list[int],
                   labelled: list[int], cfg: Config) -> tuple[list[int], list[bool]]:
    """Target view indices and, per target, whether its labels are to be read."""
    d = cfg.data
    cands = tier_views(tiers, d.target_tiers)
    if d.targets_exclude_inputs:
        cands = [i for i in cands if i not in inputs] or cands
    targets = [int(i) for i in rng.choice(cands, d.num_targets, replace=len(cands) < d.num_targets)]
    use_labels = [False] * len(targets)
    lab = [i for i in labelled if i not in inputs] or list(labelled)
    k = min(d.num_label_views, len(lab))
    if k:
        targets += [int(i) for i in rng.choice(lab, k, replace=False)]
        use_labels += [True] * k
    fill = d.num_label_views - k
    if fill:
        targets += [int(i) for i in rng.choice(cands, fill, replace=len(cands) < fill)]
        use_labels += [False] * fill
    return targets, use_labels


def make_prior(cfg: Config, raw: torch.Tensor | None, K: torch.Tensor, w2c: torch.Tensor,
               size: int) -> torch.Tensor:
    """Body-prior input [n,C,size,size] for ``model.body_prior`` from the decoded pass ``raw``
    (body_normal [n,H,W,3] world-space, or body_depth [n,H,W]; None = no body: zeros).
    K must already be scaled to ``size``."""
    mcfg = cfg.model
    n = K.shape[0]
    if mcfg.body_prior == "none":
        return torch.zeros(n, 0, size, size)
    if raw is None:  # rendered --no-body: the "0 where no body" convention
        return torch.zeros(n, mcfg.prior_channels, size, size)
    if mcfg.body_prior == "normal":
        nrm = resize_images(raw.permute(0, 3, 1, 2).float(), size)           # world, [n,3,S,S]
        if cfg.data.normal_space == "camera":
            nrm = torch.einsum("vij,vjhw->vihw", w2c[:, :3, :3].float(), nrm)
        return nrm.contiguous()
    depth = resize_nearest(raw.float(), size)                                 # [n,S,S]
    if mcfg.body_prior == "depth":
        return depth[:, None].contiguous()
    xyz = unproject_depth(depth, K.float(), w2c.float())                      # [n,S,S,3]
    return (xyz * (depth > 0)[..., None]).permute(0, 3, 1, 2).contiguous()


# ----------------------------------------------------------------------------------- datasets
class ShardViews(Dataset):
    """Samples over one split of a shards folder (see the module docstring).

    ``train=True``: keys are ``(index, epoch)`` from :class:`ResumableSampler` (a plain int means
    epoch 0) and views are drawn at random. ``train=False``: key = scan index; fixed inputs
    (``data.eval_input_views``) and every ``eval_view_stride``-th view of the target tiers plus
    every labelled view as targets (variable count: use batch size 1).
    """

    def __init__(self, shards, split: str | None, cfg: Config, resolution: int | None = None,
                 train: bool = True, max_scans: int | None = None):
        from hcdata.shards import ShardSet, open_shards
        check_data_config(cfg)
        self.ss = shards if isinstance(shards, ShardSet) else open_shards(shards)
        self.scan_ids = self.ss.scans(split)
        if max_scans:
            self.scan_ids = self.scan_ids[:max_scans]
        if not self.scan_ids:
            raise ValueError(f"{self.ss.root}: no scans in split {split!r}")
        self.cfg = cfg
        self.resolution = int(resolution or cfg.data.resolution)
        self.train = train
        self.seed = cfg.train.seed

    def __len__(self) -> int:
        return len(self.scan_ids)

    # -- view plans
    def plan(self, key) -> tuple[str, list[int], list[int], list[bool]]:
        index, epoch = key if isinstance(key, tuple) else (int(key), 0)
        sid = self.scan_ids[int(index)]
        info = self.ss.info(sid)
        tiers = info["tiers"]
        labelled = self.ss.view_indices(sid, info["labelled_views"]) if info["labelled_views"] else []
        if self.train:
            rng = np.random.default_rng([self.seed, int(epoch), int(index)])
            inputs = choose_inputs(rng, tiers, self.cfg)
            targets, use = choose_targets(rng, tiers, inputs, labelled, self.cfg)
            return sid, inputs, targets, use
        names = info["views"]
        inputs = [names.index(v) for v in self.cfg.data.eval_input_views if v in names][:self.cfg.data.k_v]
        if len(inputs) < self.cfg.data.k_v:  # rig without those names: spread deterministically
            inputs = choose_inputs(np.random.default_rng(0), tiers, self.cfg)
        stride = max(1, self.cfg.data.eval_view_stride)
        novel = [i for i in tier_views(tiers, self.cfg.data.target_tiers)
                 if i % stride == 0 and i not in inputs]
        labelled = [i for i in labelled if i not in inputs]
        targets = novel + [i for i in labelled if i not in novel]
        return sid, inputs, targets, [i in labelled for i in targets]

    def __getitem__(self, key) -> dict:
        from hcdata.shards import ShardReadError
        corrupt: list[str] = []
        index, epoch = key if isinstance(key, tuple) else (int(key), 0)
        # data.on_corrupt=skip: a damaged chunk costs that scan's sample, which is replaced by
        # the next scan's and reported in the batch ("corrupt"): the trainer counts and logs it.
        for k in range(len(self.scan_ids)):
            j = (int(index) + k) % len(self.scan_ids)
            sid, inputs, targets, use_labels = self.plan((j, epoch) if isinstance(key, tuple) else j)
            try:
                sample = self.load(sid, inputs, targets, use_labels)
            except ShardReadError as e:
                if self.cfg.data.on_corrupt != "skip" or not self.train:
                    raise
                corrupt.append(str(e))
                continue
            if self.train:
                sample["corrupt"] = corrupt
            return sample
        raise ShardReadError(f"{self.ss.root}: every scan of the split is damaged: {corrupt[0]}")

    # -- reading
    def load(self, sid: str, inputs: list[int], targets: list[int], use_labels: list[bool]) -> dict:
        mcfg = self.cfg.model
        ss, S = self.ss, self.resolution
        have = ss.passes(sid)
        views = inputs + targets
        px = ss.read(sid, views, [p for p in ("rgb", "alpha") if p in have])
        cams = ss.cameras(sid, views)
        H, W = int(cams["height"]), int(cams["width"])
        rgb = torch.from_numpy(px["rgb"]).permute(0, 3, 1, 2).float().div_(255)
        alpha = (torch.from_numpy(px["alpha"]).float().div_(255)[:, None] if "alpha" in px
                 else (rgb.amax(1, keepdim=True) > 0).float())
        rgb, alpha = resize_images(rgb, S), resize_images(alpha, S)
        K = scale_intrinsics(torch.from_numpy(cams["K"]).float(), (H, W), (S, S))
        w2c = torch.from_numpy(cams["w2c"]).float()
        nv = len(inputs)

        prior_pass = PRIOR_PASS[mcfg.body_prior]
        raw = None
        if prior_pass is not None and prior_pass in have:
            raw = torch.from_numpy(ss.read(sid, inputs, [prior_pass])[prior_pass])
        prior = make_prior(self.cfg, raw, K[:nv], w2c[:nv], S)

        labels = torch.full((len(targets), S, S), IGNORE, dtype=torch.long)
        lab_idx = [k for k, u in enumerate(use_labels) if u]
        if lab_idx:
            lab = torch.from_numpy(ss.labels(sid, [targets[k] for k in lab_idx]))
            labels[lab_idx] = resize_nearest(lab, S).long()
        return {
            "scan_id": sid,
            "images": rgb[:nv].contiguous(), "K": K[:nv].contiguous(), "w2c": w2c[:nv].contiguous(),
            "body_prior": prior.float().contiguous(),
            "target_images": rgb[nv:].contiguous(), "target_alpha": alpha[nv:].contiguous(),
            "target_K": K[nv:].contiguous(), "target_w2c": w2c[nv:].contiguous(),
            "target_labels": labels,
            "input_views": torch.tensor(inputs), "target_views": torch.tensor(targets),
        }


class ResumableSampler(DistributedSampler):
    """DistributedSampler that runs forever over epochs and can start at any sample position.

    Yields ``(index, epoch)`` keys for :class:`ShardViews`. Each epoch is a permutation seeded
    by ``(seed, epoch)``, padded to a multiple of ``num_replicas`` and strided over the ranks as
    torch's DistributedSampler does. ``start`` = samples this rank has already consumed
    (``global_step * batch_size``): a resumed run continues the exact stream.
    """

    def __init__(self, dataset, num_replicas: int = 1, rank: int = 0, shuffle: bool = True,
                 seed: int = 0, start: int = 0):
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle,
                         seed=seed, drop_last=False)
        self.start = int(start)

    def per_rank(self) -> int:
        return math.ceil(len(self.dataset) / self.num_replicas)

    def position(self, consumed: int) -> tuple[int, int]:
        """(epoch, offset in the epoch) of this rank's ``consumed``-th sample."""
        return divmod(int(consumed), self.per_rank())

    def epoch_indices(self, epoch: int) -> list[int]:
        n = len(self.dataset)
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
            idx = torch.randperm(n, generator=g).tolist()
        else:
            idx = list(range(n))
        total = self.per_rank() * self.num_replicas
        idx = (idx * math.ceil(total / n))[:total]
        return idx[self.rank:total:self.num_replicas]

    def __iter__(self) -> Iterator[tuple[int, int]]:
        epoch, offset = self.position(self.start)
        while True:
            for i in self.epoch_indices(epoch)[offset:]:
                yield (i, epoch)
            epoch, offset = epoch + 1, 0

    def __len__(self) -> int:
        return self.per_rank()


def collate(samples: list[dict]) -> dict:
    """Stack tensors, keep strings as lists."""
    out = {}
    for k in samples[0]:
        vals = [s[k] for s in samples]
        out[k] = torch.stack(vals) if isinstance(vals[0], torch.Tensor) else vals
    return out


def make_loader(dataset: ShardViews, batch_size: int, num_workers: int, sampler=None,
                pin_memory: bool = False):
    """DataLoader over ``dataset``; workers re-open the shards lazily (ShardSet is fork-safe)."""
    from torch.utils.data import DataLoader
    kw = {}
    if num_workers > 0:
        kw.update(persistent_workers=False, prefetch_factor=4)
    return DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=num_workers,
                      collate_fn=collate, pin_memory=pin_memory, drop_last=False, **kw)


def to_device(batch: dict, device) -> dict:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v)
            for k, v in batch.items()}


# ----------------------------------------------------------------------------------- sample data
DEFAULT_LABEL_VIEWS = ("full_000", "full_003", "full_006", "full_009",
                       "upper_000", "upper_006", "face_000", "face_006")


def auto_labels(scan_dir, views: Sequence[str] = DEFAULT_LABEL_VIEWS) -> list[str]:
    """Write body-prior label maps (what ``hcdata annotate --auto`` writes) for ``views``:
    0 outside the scan mask, the ``prior`` pass inside it (else ``parts``), 255 where undecided."""
    from pathlib import Path

    from hcdata import format as fmt
    from hcdata.classes import body_prior_labels
    scan_dir = Path(scan_dir)
    done = []
    for v in views:
        ppath = fmt.pass_path(scan_dir, "parts", v)
        if not ppath.is_file():
            continue
        parts = fmt.decode("parts", fmt.read_png(ppath))
        alpha = fmt.decode("alpha", fmt.read_png(fmt.pass_path(scan_dir, "alpha", v))) > 0
        prior_path = fmt.pass_path(scan_dir, "prior", v)  # garment-aware prior, when rendered
        prior = fmt.decode("prior", fmt.read_png(prior_path)) if prior_path.is_file() else None
        fmt.write_png(fmt.label_path(scan_dir, v), body_prior_labels(alpha, parts, prior))
        done.append(v)
    return done


def sample_shards(work_dir, n_scans: int = 6, size: int = 64, seed: int = 0, val_ratio: float = 0.34,
                  label_views: Sequence[str] = DEFAULT_LABEL_VIEWS):
    """Synthetic humans -> renders (size²) -> auto labels -> shards, under ``work_dir``.

    Returns the shards folder (``work_dir/shards``). Used by the tests and the demo; steps that
    already ran (renders, shards) are skipped on a second call.
    """
    import os
    from pathlib import Path
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    os.environ.setdefault("PYGLET_HEADLESS", "1")
    from hcdata.shards.pack import pack
    from hcdata.render import RenderOptions, render_all
    from hcdata.render.rig import RigConfig
    from hcdata.scans import discover_scans
    from hcdata.synth import write_samples
    work = Path(work_dir)
    scans, renders, shards = work / "scans", work / "renders", work / "shards"
    if not (shards / "index.json").is_file():
        if not scans.is_dir():
            write_samples(scans, n_scans, seed=seed)
        results = render_all(discover_scans(scans), renders,
                             RenderOptions(rig=RigConfig(width=size, height=size)))
        bad = [(r.scan_id, r.reason) for r in results if r.status == "failed"]
        if bad:
            raise RuntimeError(f"rendering sample scans failed: {bad}")
        for d in sorted(p for p in renders.iterdir() if (p / "meta.json").is_file()):
            if label_views:
                auto_labels(d, label_views)
        pack(renders, shards, val_ratio=val_ratio, seed=seed, progress=False)
    return shards
