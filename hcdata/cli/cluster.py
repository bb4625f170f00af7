"""`hcdata cluster slurm|check-fs`: the chain as Slurm job arrays (docs/cluster.md)."""
from __future__ import annotations

import shlex
from pathlib import Path
from typing import Annotated, Optional

import typer

from .common import fail, out as _out, say

cluster_app = typer.Typer(help="Run the chain on a cluster: Slurm job arrays, shared-filesystem checks.",
                          no_args_is_help=True, add_completion=False)

Multi = Optional[list[str]]


@cluster_app.command("slurm")
def slurm_command(
    source: Annotated[Optional[Path], typer.Argument(help=(
        "Scans folder (fit + render), or the captures root with --source mvhumannet|multiview (ingest). "
        "Not needed for --stage train alone."), show_default=False)] = None,
    renders: Annotated[Path, typer.Option("--renders", help="Renders folder.")] = Path("renders"),
    shards: Annotated[Path, typer.Option("--shards", help="Shards folder.")] = Path("shards"),
    kind: Annotated[str, typer.Option("--source", help="scans, mvhumannet or multiview.")] = "scans",
    jobs: Annotated[Path, typer.Option("--jobs", help="Folder for the scripts, logs/ and submitted.jsonl.")] = Path("slurm"),
    stage: Annotated[Multi, typer.Option("--stage", help=(
        "Stage(s) to write (repeatable): fit, render|ingest, annotate, fuse, pack, merge, verify, train. "
        "Default: the whole data chain; train only when named."))] = None,
    tasks: Annotated[Multi, typer.Option("--tasks", metavar="[STAGE=]N", help="Array tasks (repeatable; bare N: every stage).")] = None,
    cpus: Annotated[Multi, typer.Option("--cpus", metavar="[STAGE=]N", help="CPUs per task.")] = None,
    time_: Annotated[Multi, typer.Option("--time", metavar="[STAGE=]T", help="Time limit per task ([D-]HH:MM:SS).")] = None,
    mem: Annotated[Multi, typer.Option("--mem", metavar="[STAGE=]M", help="Memory per task (e.g. 8G).")] = None,
    args: Annotated[Multi, typer.Option("--args", metavar="STAGE=ARGS", help=(
        "Extra arguments of a stage's command, e.g. render='--size 256' or annotate=--classical."))] = None,
    partition: Annotated[Optional[str], typer.Option("--partition", "-p")] = None,
    account: Annotated[Optional[str], typer.Option("--account", "-A")] = None,
    qos: Annotated[Optional[str], typer.Option("--qos")] = None,
    sbatch_lines: Annotated[Multi, typer.Option("--sbatch", help="An extra #SBATCH line for every job (repeatable).")] = None,
    setup: Annotated[Multi, typer.Option("--setup", help=(
        "A shell line each task runs first (repeatable), e.g. 'source ~/hc/.venv/bin/activate'."))] = None,
    hcdata: Annotated[str, typer.Option("--hcdata", help="How a task runs hcdata (shell words).")] = "hcdata",
    hcmodel: Annotated[str, typer.Option("--hcmodel", help="How a task runs hcmodel (shell words).")] = "hcmodel",
    torchrun: Annotated[str, typer.Option("--torchrun", help="How a task runs torchrun (shell words).")] = "torchrun",
    name: Annotated[str, typer.Option("--name", help="Job name prefix.")] = "hc",
    run: Annotated[Optional[Path], typer.Option("--run", help="--stage train: the training run folder.")] = None,
    nodes: Annotated[int, typer.Option("--nodes", min=1, help="--stage train: nodes.")] = 1,
    procs_per_node: Annotated[int, typer.Option("--procs-per-node", min=1, help="--stage train: processes (GPUs) per node.")] = 1,
    gpus_per_node: Annotated[int, typer.Option("--gpus-per-node", min=0, help="--stage train: GPUs to ask for per node.")] = 0,
    config: Annotated[Optional[Path], typer.Option("--config", "-c", help="--stage train: hcmodel config YAML.")] = None,
    train_set: Annotated[Multi, typer.Option("--set", help="--stage train: key.sub=value override (repeatable).")] = None,
    after: Annotated[Optional[str], typer.Option("--after", help="A job id the first job waits for (afterok).")] = None,
    no_fs_check: Annotated[bool, typer.Option("--no-fs-check", help="Do not check the folders' locks (submit host and tasks).")] = False,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Print the scripts; submit nothing.")] = False,
    submit_: Annotated[bool, typer.Option("--submit", help="Submit the jobs and print their ids.")] = False,
) -> None:
    """Write one sbatch script per stage (job arrays: task k of n runs the stage with --part k/n),
    chained with afterok; --submit submits them, --dry-run prints them. The same command again
    after a failure reruns only what is missing: every stage skips its finished work."""
    from ..cluster import (ChainSpec, ClusterError, Resources, SlurmOptions, TrainSpec, build, check_folder,
                           default_stages, parse_stage_values, submit, write_scripts)
    from ..cluster.config import DEFAULT_RESOURCES, SOURCES

    if dry_run == submit_:
        fail("say --dry-run (print the scripts) or --submit (submit them)")
    try:
        if kind not in SOURCES:
            raise ClusterError(f"--source {kind}: one of {', '.join(SOURCES)}")
        values = {w: parse_stage_values(v, w) for w, v in
                  (("tasks", tasks), ("cpus", cpus), ("time", time_), ("mem", mem))}
        extra_args = parse_stage_values(args, "args")
        resources = {}
        for s, d in DEFAULT_RESOURCES.items():
            try:
                resources[s] = Resources(tasks=int(values["tasks"].get(s, d.tasks)),
                                         cpus=int(values["cpus"].get(s, d.cpus)),
                                         time=values["time"].get(s, d.time), mem=values["mem"].get(s, d.mem))
            except ValueError:
                raise ClusterError(f"{s}: --tasks and --cpus take whole numbers") from None
        source, renders, shards, run = (None if p is None else p.resolve() for p in (source, renders, shards, run))
        spec = ChainSpec(source=source, renders=renders, shards=shards, kind=kind, resources=resources,
                         args={s: shlex.split(a) for s, a in extra_args.items()})
        opts = SlurmOptions(partition=partition, account=account, qos=qos, extra=list(sbatch_lines or []),
                            setup=list(setup or []), hcdata=hcdata, hcmodel=hcmodel, torchrun=torchrun, name=name,
                            workdir=Path.cwd(), fs_check=not no_fs_check)
        train = (TrainSpec(shards=shards, out=run, nodes=nodes, procs_per_node=procs_per_node,
                           gpus_per_node=gpus_per_node, config=config, overrides=list(train_set or []))
                 if run is not None else None)
        stages = list(stage or default_stages(kind))
        jobs_list = build(spec, opts, jobs.resolve() / "logs", stages, train)
    except ClusterError as e:
        fail(str(e))
    if dry_run:
        for job in jobs_list:
            _out.print(f"# ---- {job.stage}" + (f" (after {', '.join(job.after)})" if job.after else ""),
                       markup=False, highlight=False)
            _out.print(job.script, markup=False, highlight=False, end="")
        return
    if source is not None and not source.is_dir() and any(j.stage in ("fit", "render", "ingest") for j in jobs_list):
        fail(f"{source}: not a folder")
    for d in (renders, shards):
        d.mkdir(parents=True, exist_ok=True)
    if not no_fs_check:
        folders = sorted({p for j in jobs_list for p in j.check if Path(p).is_dir()}, key=str)
        problems = [p for f in folders for p in check_folder(f, hdf5=Path(f) == shards)]
        if problems:
            fail(problems[0] + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""))
    try:
        paths = write_scripts(jobs_list, jobs)
        ids = submit(jobs_list, paths, jobs, after=after)
    except (ClusterError, OSError) as e:
        fail(str(e))
    for (st, jid), p in zip(ids, paths):
        typer.echo(f"{st}\t{jid}\t{p}")


@cluster_app.command("check-fs")
def check_fs_command(
    folders: Annotated[Optional[list[Path]], typer.Argument(help="Folders whose flock locks must hold.")] = None,
    hdf5: Annotated[Optional[list[Path]], typer.Option("--hdf5", help="Also check HDF5 file locking here (repeatable).")] = None,
) -> None:
    """Check that flock (and HDF5 file locking) work in each folder, as the stages' locks need:
    a probe lock must exclude a second open file, and the mount must not make flock node-local
    (NFS local_lock / nolock, Lustre localflock). One line and exit 1 on a problem."""
    from ..cluster import check_folder

    todo = [(f, False) for f in folders or []] + [(f, True) for f in hdf5 or []]
    problems = [p for f, h in todo for p in check_folder(f, hdf5=h)]
    for p in problems:
        say(p)
    if problems:
        raise typer.Exit(1)
