"""What `hcdata cluster slurm` is told: the Slurm account side, each stage's resources, the
folders of the chain and the training job. Plain dataclasses; the scripts come from
sbatch.py, the order of the stages from chain.py."""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

DATA_STAGES = ("fit", "render", "ingest", "annotate", "fuse", "pack", "merge", "verify")
STAGES = DATA_STAGES + ("train",)
ARRAY_STAGES = ("fit", "render", "ingest", "annotate", "fuse", "pack")  # the rest run once
SOURCES = ("scans", "mvhumannet", "multiview")  # scans: fit + render; captures: ingest
_TIME = re.compile(r"^(\d+-)?\d+(:\d{1,2}){0,2}$")  # Slurm's [D-]HH[:MM[:SS]] / minutes
_MEM = re.compile(r"^\d+[KMGT]?$")
_NAME = re.compile(r"^[A-Za-z0-9_.+-]+$")


class ClusterError(ValueError):
    """A bad option or an sbatch that failed: one line."""


@dataclass
class Resources:
    """One stage: array tasks (ignored for merge / verify), CPUs per task, time, memory."""
    tasks: int = 1
    cpus: int = 2
    time: str = "4:00:00"
    mem: str | None = None

    def validate(self, stage: str) -> None:
        if self.tasks < 1 or self.cpus < 1:
            raise ClusterError(f"{stage}: tasks and cpus must be >= 1 (got {self.tasks}, {self.cpus})")
        if not _TIME.match(self.time):
            raise ClusterError(f"{stage}: time {self.time!r} is not a Slurm time ([D-]HH:MM:SS)")
        if self.mem is not None and not _MEM.match(self.mem):
            raise ClusterError(f"{stage}: mem {self.mem!r} is not a Slurm size (e.g. 8G)")


# Defaults for a first run; size the arrays from the per-scan times in docs/cluster.md.
DEFAULT_RESOURCES = {
    "fit": Resources(tasks=8, cpus=2, time="8:00:00", mem="8G"),
    "render": Resources(tasks=8, cpus=2, time="4:00:00", mem="8G"),
    "ingest": Resources(tasks=8, cpus=2, time="4:00:00", mem="8G"),
    "annotate": Resources(tasks=4, cpus=2, time="2:00:00", mem="4G"),
    "fuse": Resources(tasks=4, cpus=2, time="2:00:00", mem="4G"),
    "pack": Resources(tasks=4, cpus=2, time="4:00:00", mem="8G"),
    "merge": Resources(tasks=1, cpus=1, time="0:30:00", mem="2G"),
    "verify": Resources(tasks=1, cpus=2, time="2:00:00", mem="4G"),
    "train": Resources(tasks=1, cpus=8, time="48:00:00", mem=None),
}


@dataclass
class SlurmOptions:
    """The site side: where jobs go and how a task gets the toolkit on its PATH."""
    partition: str | None = None
    account: str | None = None
    qos: str | None = None
    extra: list[str] = field(default_factory=list)   # more '#SBATCH ...' lines, verbatim
    setup: list[str] = field(default_factory=list)   # shell lines before the command (module load, venv)
    hcdata: str = "hcdata"                           # how a task runs hcdata
    hcmodel: str = "hcmodel"
    torchrun: str = "torchrun"
    name: str = "hc"                                 # job name prefix
    workdir: Path = Path(".")                        # every task cds here first
    fs_check: bool = True                            # each task checks its folders' locks first

    def validate(self) -> None:
        for what, v in (("partition", self.partition), ("account", self.account), ("qos", self.qos)):
            if v is not None and not _NAME.match(v):
                raise ClusterError(f"--{what} {v!r}: letters, digits and _.+- only")
        if not _NAME.match(self.name):
            raise ClusterError(f"--name {self.name!r}: letters, digits and _.+- only")
        for line in self.extra:
            if "\n" in line or not line.strip():
                raise ClusterError(f"--sbatch {line!r}: one non-empty line each")
        for line in self.setup:
            if "\n" in line:
                raise ClusterError(f"--setup {line!r}: one line each")


@dataclass
class ChainSpec:
    """The data chain's folders and per-stage options."""
    source: Path | None                              # scans folder, or the captures root
    renders: Path
    shards: Path
    kind: str = "scans"                              # one of SOURCES
    stages: tuple = ()                               # empty: the whole chain for kind
    resources: dict = field(default_factory=dict)    # stage -> Resources (missing: defaults)
    args: dict = field(default_factory=dict)         # stage -> extra arguments (a list of words)

    def resource(self, stage: str) -> Resources:
        return self.resources.get(stage) or DEFAULT_RESOURCES[stage]


@dataclass
class TrainSpec:
    """The training job: nodes x processes per node under srun torchrun."""
    shards: Path
    out: Path
    nodes: int = 1
    procs_per_node: int = 1                          # torchrun --nproc_per_node (GPUs per node)
    gpus_per_node: int = 0                           # '#SBATCH --gpus-per-node' (0: none asked)
    config: Path | None = None
    overrides: list[str] = field(default_factory=list)

    def validate(self) -> None:
        if self.nodes < 1 or self.procs_per_node < 1 or self.gpus_per_node < 0:
            raise ClusterError("--nodes and --procs-per-node must be >= 1, --gpus-per-node >= 0")


def parse_stage_values(items: list[str] | None, what: str) -> dict[str, str]:
    """``STAGE=VALUE`` options (``--tasks render=16``) as a dict; a bare VALUE sets every stage."""
    out: dict[str, str] = {}
    for it in items or []:
        if "=" in it:
            stage, value = it.split("=", 1)
            if stage not in STAGES:
                raise ClusterError(f"--{what} {it}: unknown stage {stage!r} (one of {', '.join(STAGES)})")
            out[stage] = value
        else:
            for s in STAGES:
                out.setdefault(s, it)
    return out
