"""Rendezvous from the Slurm environment, for ``srun hcmodel train`` without torchrun (one
Slurm task per process): RANK = SLURM_PROCID, WORLD_SIZE = SLURM_NTASKS, LOCAL_RANK =
SLURM_LOCALID, MASTER_ADDR = the first host of SLURM_JOB_NODELIST (as ``scontrol show
hostnames`` lists it), MASTER_PORT = 20000 + job id mod 20000 -- the same rule as the sbatch
template of ``hcdata cluster slurm --stage train`` (docs/cluster.md), which starts torchrun
with these values instead. Under torchrun (WORLD_SIZE set) nothing here is used."""
from __future__ import annotations

import re
import shutil
import subprocess


def master_port(job_id: str | int) -> int:
    return 20000 + int(job_id) % 20000


def first_host(nodelist: str) -> str:
    """First host of a Slurm hostlist (``gpu[003-005,9],cpu1`` -> ``gpu003``): scontrol when
    present, else the same rule parsed here (one bracket group)."""
    if shutil.which("scontrol"):
        try:
            p = subprocess.run(["scontrol", "show", "hostnames", nodelist], capture_output=True, text=True,
                               timeout=30)
            if p.returncode == 0 and p.stdout.split():
                return p.stdout.split()[0]
        except (OSError, subprocess.TimeoutExpired):
            pass
    m = re.match(r"^([^,\[]+)(?:\[([^\]]+)\])?", nodelist.strip())
    if not m:
        raise ValueError(f"SLURM_JOB_NODELIST {nodelist!r}: not a host list")
    prefix, ranges = m.group(1), m.group(2)
    if not ranges:
        return prefix
    first = ranges.split(",")[0].split("-")[0]
    return prefix + first  # keeps the zero padding, as scontrol does


def rendezvous(env) -> dict | None:
    """torchrun's variables from a Slurm step's environment, or None when this is not a
    multi-task srun step (or torchrun already set them)."""
    if "WORLD_SIZE" in env or "SLURM_STEP_NUM_TASKS" not in env:  # srun steps only, not the batch script
        return None
    try:
        ntasks = int(env["SLURM_STEP_NUM_TASKS"])
    except ValueError:
        return None
    if ntasks < 2:
        return None
    return {"RANK": env["SLURM_PROCID"], "WORLD_SIZE": str(ntasks), "LOCAL_RANK": env.get("SLURM_LOCALID", "0"),
            "MASTER_ADDR": env.get("MASTER_ADDR") or first_host(env["SLURM_JOB_NODELIST"]),
            "MASTER_PORT": env.get("MASTER_PORT") or str(master_port(env["SLURM_JOB_ID"]))}
