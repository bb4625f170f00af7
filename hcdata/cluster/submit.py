"""Write the chain's scripts into the jobs folder and submit them with ``sbatch --parsable``,
each with ``--dependency=afterok:<job id of the one before>``.

    JOBS/NN-<stage>.sbatch     the scripts (rewritten on every call; a resubmit uses them)
    JOBS/logs/<stage>-<job>_<task>.log   one log per array task (<stage>-<job>.log for one job)
    JOBS/submitted.jsonl       a line per submission: time, stage, job id, script
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

from .config import ClusterError
from .sbatch import Job


def write_scripts(jobs: list[Job], jobs_dir: Path) -> list[Path]:
    from ..format import atomic_write_bytes

    jobs_dir.mkdir(parents=True, exist_ok=True)
    (jobs_dir / "logs").mkdir(exist_ok=True)
    paths = []
    for k, job in enumerate(jobs):
        p = jobs_dir / f"{k:02d}-{job.stage}.sbatch"
        atomic_write_bytes(p, job.script.encode())
        os.chmod(p, 0o755)
        paths.append(p)
    return paths


def sbatch_command() -> str:
    exe = shutil.which("sbatch")
    if exe is None:
        raise ClusterError("sbatch not found on PATH: submit from a Slurm login node (or use --dry-run)")
    return exe


def parse_job_id(stdout: str) -> str:
    """``sbatch --parsable`` prints ``jobid`` or ``jobid;cluster``."""
    first = stdout.strip().splitlines()[-1] if stdout.strip() else ""
    jid = first.split(";", 1)[0]
    if not jid.isdigit():
        raise ClusterError(f"sbatch printed no job id ({stdout.strip()[:200]!r})")
    return jid


def submit(jobs: list[Job], paths: list[Path], jobs_dir: Path, after: str | None = None) -> list[tuple[str, str]]:
    """Submit in order; ``after`` is a job id the first one waits for. Returns (stage, job id)."""
    exe = sbatch_command()
    ids: dict[str, str] = {}
    out = []
    for job, path in zip(jobs, paths):
        cmd = [exe, "--parsable"]
        deps = [ids[s] for s in job.after if s in ids] or ([after] if after and not out else [])
        if deps:
            cmd.append("--dependency=afterok:" + ":".join(deps))
        cmd.append(str(path))
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode != 0:
            msg = " ".join((p.stderr or p.stdout).split())[:300]
            raise ClusterError(f"sbatch {path.name} failed ({msg}); submitted before it: "
                               f"{', '.join(f'{s} {j}' for s, j in out) or 'nothing'}")
        jid = parse_job_id(p.stdout)
        ids[job.stage] = jid
        out.append((job.stage, jid))
        with open(jobs_dir / "submitted.jsonl", "a") as f:
            f.write(json.dumps({"time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "stage": job.stage,
                                "job": jid, "array": job.array, "after": deps, "script": str(path)}) + "\n")
    return out
