"""The `hcdata` command line, a thin layer over the stages: one module per command group over
common.py (consoles, `--part`, progress, the one printer of user data). Imports point one way:
this file -> the command modules -> common."""
from __future__ import annotations

import typer

from annotate.cli import annotate_command

from .cluster import cluster_app
from .fit import fit_command
from .ingest import ingest_app
from .labels import labels_app
from .models import models_app
from .pack import pack_command, verify_command
from .render import preview_command, render_command, synth_command
from .report import report_command

app = typer.Typer(help="HumanCrafter data toolkit: render scans, ingest captures, annotate parts, fuse and score "
                       "labels, report on a dataset, pack shards.",
                  no_args_is_help=True, add_completion=False)

app.command("render")(render_command)
app.command("preview")(preview_command)
app.command("synth")(synth_command)
app.command("annotate")(annotate_command)
app.command("pack")(pack_command)
app.command("verify")(verify_command)
app.command("report")(report_command)
app.command("fit")(fit_command)
app.add_typer(labels_app, name="labels")
app.add_typer(ingest_app, name="ingest")
app.add_typer(models_app, name="models")
app.add_typer(cluster_app, name="cluster")

__all__ = ["app"]
