"""One sbatch script as text: the ``#SBATCH`` header from the options, then the task's shell body.

A job array's task ``k`` of ``n`` runs its stage with ``--part k/n``. ``n`` is written into the
script rather than read from SLURM_ARRAY_TASK_COUNT, so that resubmitting one task alone
(``sbatch --array=3 render.sbatch``, docs/cluster.md) still gets the share it had.
"""
from __future__ import annotations

import shlex
from dataclasses import dataclass, field
from pathlib import Path

from .config import Resources, SlurmOptions

HEADER = "# written by `hcdata cluster slurm`; rerunnable: the stage skips the work already done"


@dataclass
class Job:
    """One sbatch script of the chain."""
    stage: str
    script: str                      # the text
    array: int | None = None         # tasks of the array; None: a single job
    after: list[str] = field(default_factory=list)  # stages it waits for (afterok)
    check: list[Path] = field(default_factory=list)  # folders whose locks it checks first


def q(x) -> str:
    return shlex.quote(str(x))


def header(opts: SlurmOptions, stage: str, res: Resources, logs: Path, array: int | None,
           nodes: int | None = None, extra: list[str] = ()) -> list[str]:
    lines = ["#!/bin/bash", f"#SBATCH --job-name={opts.name}-{stage}"]
    if array is not None:
        lines.append(f"#SBATCH --array=0-{array - 1}")
        lines.append(f"#SBATCH --output={logs}/{stage}-%A_%a.log")  # one file per task
    else:
        lines.append(f"#SBATCH --output={logs}/{stage}-%j.log")
    if nodes is not None:
        lines += [f"#SBATCH --nodes={nodes}", "#SBATCH --ntasks-per-node=1"]
    lines.append(f"#SBATCH --cpus-per-task={res.cpus}")
    lines.append(f"#SBATCH --time={res.time}")
    if res.mem:
        lines.append(f"#SBATCH --mem={res.mem}")
    for flag, v in (("partition", opts.partition), ("account", opts.account), ("qos", opts.qos)):
        if v:
            lines.append(f"#SBATCH --{flag}={v}")
    # a stage whose predecessor failed is dropped, not left pending forever
    lines.append("#SBATCH --kill-on-invalid-dep=yes")
    lines += list(extra)
    for line in opts.extra:
        line = line.strip()
        lines.append(line if line.startswith("#SBATCH") else f"#SBATCH {line}")
    return lines


def body(opts: SlurmOptions, stage: str, prog: str, args: list, array: int | None,
         check: list[Path] = (), hdf5_check: list[Path] = (), raw: str | None = None) -> list[str]:
    """The shell part: ``prog`` (shell text from the options, e.g. ``hcdata`` or ``python -m
    hcdata``) and its ``args`` (quoted here; the word ``{PART}`` becomes the task's share).
    ``raw`` replaces the command with shell text of the caller's."""
    lines = [HEADER, "set -euo pipefail", f"cd {q(Path(opts.workdir).resolve())}"]
    lines += list(opts.setup)
    lines += ['export OMP_NUM_THREADS="${SLURM_CPUS_PER_TASK:-1}"',
              'export MKL_NUM_THREADS="${SLURM_CPUS_PER_TASK:-1}"']
    if array is not None:
        lines.append(f'PART="${{SLURM_ARRAY_TASK_ID:?not a job array task}}/{array}"')
        where = 'part $PART, job ${SLURM_ARRAY_JOB_ID:-?}_${SLURM_ARRAY_TASK_ID}'
    else:
        where = 'job ${SLURM_JOB_ID:-?}'
    lines.append(f'echo "hcdata-cluster: {stage} {where} on $(hostname -s) at $(date -u +%FT%TZ)" >&2')
    if opts.fs_check and (check or hdf5_check):
        lines.append(" ".join([opts.hcdata, "cluster", "check-fs", *(q(p) for p in check),
                               *(f"--hdf5 {q(p)}" for p in hdf5_check)]))
    if raw is not None:
        lines.append(raw)
    else:
        lines.append(" ".join([prog, *('"$PART"' if a == "{PART}" else q(a) for a in args)]))
    lines.append(f'echo "hcdata-cluster: {stage} {where} done" >&2')
    return lines


def script(header_lines: list[str], body_lines: list[str]) -> str:
    return "\n".join(header_lines + body_lines) + "\n"
