"""The data chain as sbatch jobs, in order, each waiting (afterok) for the one before:

    fit -> render (or ingest, for captures) -> annotate --auto -> labels fuse -> pack parts
        -> pack --merge -> verify [-> train]

fit, render/ingest, annotate, fuse and pack are job arrays whose task k of n runs the stage
with ``--part k/n``; merge and verify run once. Every stage resumes, so the same chain
submitted again after a failure does only what is missing (fit and render skip finished scans,
``annotate --auto --skip-done`` and ``labels fuse --skip-done`` skip labelled and fused ones,
pack skips what its part manifest holds, merge is idempotent). Per-scan failures are listed
and do not fail a task (``--keep-going``); a task fails when its stage cannot run.
"""
from __future__ import annotations

from pathlib import Path

from . import sbatch
from .config import ARRAY_STAGES, ChainSpec, ClusterError, SlurmOptions, TrainSpec
from .sbatch import Job


def default_stages(kind: str) -> tuple:
    first = ("fit", "render") if kind == "scans" else ("ingest",)
    return first + ("annotate", "fuse", "pack", "merge", "verify")


def stage_args(spec: ChainSpec, stage: str) -> tuple[str, list]:
    """(program, arguments) of one stage; ``{PART}`` is the task's share."""
    res = spec.resource(stage)
    extra = list(spec.args.get(stage, []))
    src, renders, shards = str(spec.source), str(spec.renders), str(spec.shards)
    if stage == "fit":
        return "hcdata", ["fit", src, "--part", "{PART}", "--workers", str(res.cpus), "--keep-going", *extra]
    if stage == "render":
        return "hcdata", ["render", src, "--out", renders, "--part", "{PART}", "--workers", str(res.cpus), *extra]
    if stage == "ingest":
        return "hcdata", ["ingest", spec.kind, src, "--out", renders, "--part", "{PART}",
                          "--workers", str(res.cpus), *extra]
    if stage == "annotate":
        return "hcdata", ["annotate", "--renders", renders, "--auto", "--part", "{PART}", "--skip-done",
                          "--keep-going", "--threads", str(res.cpus), *extra]
    if stage == "fuse":
        return "hcdata", ["labels", "fuse", renders, "--part", "{PART}", "--skip-done", "--keep-going", *extra]
    if stage == "pack":
        return "hcdata", ["pack", renders, "--out", shards, "--part", "{PART}", "--workers", str(res.cpus),
                          "--quiet", *extra]
    if stage == "merge":
        return "hcdata", ["pack", "--merge", "--out", shards, "--quiet", *extra]
    if stage == "verify":
        return "hcdata", ["verify", shards, *extra]
    raise ClusterError(f"unknown stage {stage!r}")


def stage_checks(spec: ChainSpec, stage: str) -> tuple[list[Path], list[Path]]:
    """Folders whose locks a stage relies on: (flock, flock + HDF5)."""
    return {
        "fit": ([spec.source], []),       # fit writes into the scan folders
        "render": ([spec.renders], []),
        "ingest": ([spec.renders], []),
        "annotate": ([spec.renders], []),
        "fuse": ([spec.renders], []),
        "pack": ([], [spec.shards]),
        "merge": ([], [spec.shards]),
        "verify": ([], []),
    }[stage]


def data_job(spec: ChainSpec, opts: SlurmOptions, stage: str, logs: Path) -> Job:
    res = spec.resource(stage)
    res.validate(stage)
    array = res.tasks if stage in ARRAY_STAGES else None
    prog, args = stage_args(spec, stage)
    prog = opts.hcdata if prog == "hcdata" else prog
    check, hdf5 = stage_checks(spec, stage)
    lines = sbatch.header(opts, stage, res, logs, array) + sbatch.body(opts, stage, prog, args, array, check, hdf5)
    return Job(stage, sbatch.script(lines, []), array=array, check=check + hdf5)


def train_job(tr: TrainSpec, opts: SlurmOptions, res, logs: Path) -> Job:
    """Training over ``tr.nodes`` nodes: one srun task per node starts torchrun, which starts
    ``procs_per_node`` trainer processes; the rendezvous comes from the Slurm environment
    (hcmodel/slurm.py does the same for `srun hcmodel train` without torchrun)."""
    tr.validate()
    res.validate("train")
    extra = [f"#SBATCH --gpus-per-node={tr.gpus_per_node}"] if tr.gpus_per_node else []
    cmd = [opts.hcmodel, "train", sbatch.q(tr.shards), "--out", sbatch.q(tr.out)]
    if tr.config is not None:
        cmd += ["--config", sbatch.q(tr.config)]
    cmd += [sbatch.q(o) for o in tr.overrides]
    # hcmodel's CLI is a console script: torchrun takes --no-python and the command itself
    launcher = (f"{opts.torchrun} --nnodes=\"$SLURM_NNODES\" --node_rank=\"$SLURM_NODEID\" "
                f"--nproc_per_node={tr.procs_per_node} --master_addr=\"$MASTER_ADDR\" "
                "--master_port=\"$MASTER_PORT\" --no-python")
    raw = "\n".join([
        # the first host of the allocation holds the rendezvous; the port follows the job id
        'export MASTER_ADDR="$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)"',
        'export MASTER_PORT="$((20000 + SLURM_JOB_ID % 20000))"',
        'echo "hcdata-cluster: train on $SLURM_NNODES node(s), rendezvous $MASTER_ADDR:$MASTER_PORT" >&2',
        # single quotes: SLURM_NODEID must be each srun task's own, expanded on its node
        f"srun --ntasks-per-node=1 --kill-on-bad-exit=1 bash -c {sbatch.q(launcher + ' ' + ' '.join(cmd))}",
    ])
    lines = (sbatch.header(opts, "train", res, logs, None, nodes=tr.nodes, extra=extra)
             + sbatch.body(opts, "train", opts.hcmodel, [], None, raw=raw))
    # no lock check: the trainer only reads the shards (often a read-only dataset folder)
    return Job("train", sbatch.script(lines, []), array=None, check=[])


def build(spec: ChainSpec, opts: SlurmOptions, logs: Path, stages: list[str],
          train: TrainSpec | None = None) -> list[Job]:
    """The jobs of ``stages`` in chain order, each after the one before it."""
    opts.validate()
    order = list(default_stages(spec.kind)) + ["train"]
    unknown = [s for s in stages if s not in order]
    if unknown:
        raise ClusterError(f"--stage {unknown[0]}: not a stage of the {spec.kind} chain ({', '.join(order)})")
    jobs: list[Job] = []
    for stage in [s for s in order if s in stages]:
        if stage == "train":
            if train is None:
                raise ClusterError("--stage train needs --run OUT (the training run folder)")
            job = train_job(train, opts, spec.resource("train"), logs)
        else:
            if spec.source is None:
                raise ClusterError(f"--stage {stage} needs the SOURCE folder (scans or captures)")
            job = data_job(spec, opts, stage, logs)
        if jobs:
            job.after = [jobs[-1].stage]
        jobs.append(job)
    return jobs
