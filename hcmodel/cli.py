"""``hcmodel`` command line: train, eval, infer, config.

    hcmodel train shards/ --config configs/demo.yaml --out runs/demo --set train.lr=1e-4 model.n_blocks=4
    torchrun --nproc_per_node 8 -m hcmodel train shards/ -c configs/paper.yaml -o runs/paper
    hcmodel eval shards/ --ckpt runs/demo                  # latest checkpoint of the run
    hcmodel infer me.png --ckpt runs/demo --camera full_000 --body-normal me_normal.png -o out/
    hcmodel infer --from-renders renders/0001 --views full_000 --ckpt runs/demo -o out/
    hcmodel config -c configs/demo.yaml --set train.lr=1e-4   # print the resolved config

Overrides: ``--set key.sub=value`` (repeatable) and/or trailing ``key.sub=value`` arguments,
values parsed as YAML (``1e-4`` is read as a number here, unlike plain YAML 1.1).
"""
from __future__ import annotations

import json
import re
from pathlib import Path
from typing import List, Optional

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="HumanCrafter model: train, evaluate, infer.")

_FLOAT = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)[eE][+-]?\d+$")


def normalize_overrides(items: list[str] | None) -> list[str]:
    """``key=1e-4`` -> ``key=0.0001`` (YAML 1.1 reads 1e-4 as a string); other values unchanged."""
    out = []
    for it in items or []:
        if "=" not in it:
            raise typer.BadParameter(f"override {it!r} must look like key.sub=value")
        k, v = it.split("=", 1)
        if _FLOAT.match(v.strip()):
            v = repr(float(v))
        out.append(f"{k}={v}")
    return out


def _one_line_errors(command: str):
    """Expected failures (bad config, data, checkpoint, output folder) as one line, rc 1;
    HC_TRACEBACK=1 shows the traceback instead."""
    import contextlib
    import os
    import sys

    @contextlib.contextmanager
    def guard():
        from hcdata.shards import ShardError

        from .train import NonFiniteParameters
        try:
            yield
        except (ShardError, NonFiniteParameters, ValueError, TypeError, KeyError, OSError) as e:
            if os.environ.get("HC_TRACEBACK"):
                raise
            msg = e.args[0] if isinstance(e, KeyError) and e.args else e
            text = " ".join(str(msg).split()) or type(e).__name__
            typer.echo(f"hcmodel {command}: error: {text}", err=True)
            sys.exit(1)
    return guard()


def _config(config: Optional[Path], sets: list[str] | None, extra: list[str] | None):
    from .config import load_config
    return load_config(config, normalize_overrides((sets or []) + (extra or [])))


@app.command()
def train(shards: Path = typer.Argument(..., help="shards folder (hcdata pack output)"),
          overrides: Optional[List[str]] = typer.Argument(None, help="key.sub=value overrides"),
          config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML config"),
          out: Path = typer.Option(Path("runs/default"), "--out", "-o", help="run folder"),
          set_: Optional[List[str]] = typer.Option(None, "--set", help="key.sub=value (repeatable)"),
          no_resume: bool = typer.Option(False, "--no-resume", help="ignore checkpoints in --out")):
    """Train (auto-resumes from the latest checkpoint in --out). Works under torchrun."""
    from .train import train as run
    with _one_line_errors("train"):
        cfg = _config(config, set_, overrides)
        summary = run(cfg, shards, out, resume=not no_resume)
    if summary["world_size"] == 1 or int(__import__("os").environ.get("RANK", "0")) == 0:
        typer.echo(json.dumps({k: summary[k] for k in ("run_dir", "step", "skipped_steps", "checkpoint",
                                                       "ranks_in_sync", "wall_s")}, indent=1))


@app.command("eval")
def eval_(shards: Path = typer.Argument(..., help="shards folder"),
          ckpt: Path = typer.Option(..., "--ckpt", help="checkpoint file or run folder"),
          split: str = typer.Option("val", help="train | val"),
          resolution: Optional[int] = typer.Option(None, help="default: last training stage's"),
          max_scans: Optional[int] = typer.Option(None, help="evaluate the first N scans only"),
          out: Optional[Path] = typer.Option(None, "--out", "-o", help="metrics JSON path"),
          set_: Optional[List[str]] = typer.Option(None, "--set", help="key.sub=value on the saved config")):
    """Print the paper's table row (PSNR, SSIM, LPIPS, mIoU, mAcc; + pixel accuracies) and write metrics JSON."""
    from .evaluate import evaluate, format_table
    m = evaluate(ckpt, shards, split=split, overrides=normalize_overrides(set_),
                 resolution=resolution, max_scans=max_scans, out_json=out)
    typer.echo(format_table({f"{Path(m['checkpoint']).parent.parent.name}@{m['step']}": m}))
    if "majority_miou" in m:
        typer.echo(f"(majority-class baseline: mIoU {m['majority_miou']:.3f}, mAcc {m['majority_macc']:.3f}, "
                   f"pixel Acc {m['majority_acc']:.3f}, foreground {m['majority_acc_fg']:.3f}; "
                   f"{m['n_images']} views of {m['n_scans']} scans at {m['resolution']}²)")
    typer.echo(f"metrics: {m['metrics_json']}")


@app.command()
def infer(images: Optional[List[Path]] = typer.Argument(None, help="input view PNG(s)"),
          ckpt: Path = typer.Option(..., "--ckpt", help="checkpoint file or run folder"),
          out: Path = typer.Option(Path("infer_out"), "--out", "-o"),
          camera: Optional[str] = typer.Option(None, "--camera",
                                               help="preset names (full_000,full_006) or cameras .json"),
          body_normal: Optional[List[Path]] = typer.Option(None, "--body-normal", help="per input view"),
          from_renders: Optional[Path] = typer.Option(None, "--from-renders", help="renders/<scan_id>"),
          views: Optional[List[str]] = typer.Option(None, "--views", help="input views of --from-renders"),
          resolution: Optional[int] = typer.Option(None),
          set_: Optional[List[str]] = typer.Option(None, "--set", help="key.sub=value on the saved config")):
    """Reconstruct semantic Gaussians: gaussians.ply + novel-view RGB / segmentation PNGs."""
    from .infer import infer as run
    vs = [v for item in (views or []) for v in item.split(",") if v]
    r = run(ckpt, out, images=[str(p) for p in images or []], cameras=camera,
            body_normals=[str(p) for p in body_normal or []], from_renders=from_renders,
            views=vs, resolution=resolution, overrides=normalize_overrides(set_))
    typer.echo(json.dumps({k: v for k, v in r.items() if k != "psnr_per_view"}, indent=1))


@app.command("config")
def show_config(config: Optional[Path] = typer.Option(None, "--config", "-c"),
                set_: Optional[List[str]] = typer.Option(None, "--set"),
                overrides: Optional[List[str]] = typer.Argument(None)):
    """Print the resolved config (defaults <- preset <- YAML <- overrides) as YAML."""
    from .checkpoint import config_text
    typer.echo(config_text(_config(config, set_, overrides)))


if __name__ == "__main__":
    app()
