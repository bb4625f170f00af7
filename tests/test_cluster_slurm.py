"""The chain on a real Slurm: a throwaway single-node cluster (tools/slurm_local.sh: munged,
slurmctld, slurmd under a temp dir), the data chain as job arrays on a few synthetic humans
(one fit refuses: a box; one bad scan: an empty mesh; one human without its body, which fit
fits), compared chunk for chunk with the same chain run on one machine without --part; one
array task cancelled, the chain resubmitted, nothing done twice; then training under srun
torchrun with 2 processes on the packed shards.

Runs with `make cluster-test` (HCDATA_SLURM_TEST=1, root, Debian's slurm-wlm + munge); skips
otherwise, and when the cluster cannot start."""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "slurm_local.sh"
PY = sys.executable
SIZE = "64"


def _which(b):
    return shutil.which(b) or (f"/usr/sbin/{b}" if os.path.exists(f"/usr/sbin/{b}") else None)


def _skip_reason():
    if os.environ.get("HCDATA_SLURM_TEST") != "1":
        return "the Slurm test runs with `make cluster-test` (HCDATA_SLURM_TEST=1)"
    missing = [b for b in ("sbatch", "squeue", "scancel", "srun", "slurmctld", "slurmd", "munged") if not _which(b)]
    if missing:
        return f"Slurm not installed ({', '.join(missing)} missing; `make cluster-setup`)"
    if os.geteuid() != 0:
        return "the local Slurm cluster needs root"
    return None


pytestmark = pytest.mark.skipif(_skip_reason() is not None, reason=_skip_reason() or "")


@pytest.fixture(scope="module")
def slurm(tmp_path_factory):
    d = tmp_path_factory.mktemp("slurm")
    p = subprocess.run(["bash", str(TOOL), "start", str(d)], capture_output=True, text=True, timeout=120)
    if p.returncode != 0:
        subprocess.run(["bash", str(TOOL), "stop", str(d)], capture_output=True, timeout=60)
        pytest.skip(f"Slurm could not start here: {p.stderr.strip().splitlines()[-1:]}")
    env = {**os.environ, "SLURM_CONF": str(d / "slurm.conf"), "PATH": os.environ["PATH"] + ":/usr/sbin",
           "PYTHONPATH": os.pathsep.join([str(ROOT)] + [x for x in os.environ.get("PYTHONPATH", "").split(os.pathsep) if x]),
           "PYOPENGL_PLATFORM": "egl", "PYGLET_HEADLESS": "1"}
    pids = [int((d / f"{n}.pid").read_text()) for n in ("munged", "slurmctld", "slurmd")]
    try:
        yield env
    finally:
        subprocess.run(["bash", str(TOOL), "stop", str(d)], capture_output=True, timeout=60)
        for pid in pids:  # every daemon it started is gone
            assert not _alive(pid), f"daemon {pid} still running"


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}").exists() and "Z" not in Path(f"/proc/{pid}/stat").read_text().split()[2]


def run(cmd, env, cwd=None, timeout=600, ok=True):
    p = subprocess.run([str(c) for c in cmd], env=env, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    if ok:
        assert p.returncode == 0, f"{cmd}: rc {p.returncode}\n{p.stdout[-2000:]}\n{p.stderr[-3000:]}"
    return p


def make_scans(out: Path, env) -> None:
    """3 synthetic humans (one with its body removed: fit fits it), a box (fit refuses: no
    person) and an empty mesh (a bad scan: fit and render fail it, one line each)."""
    run([PY, "-m", "hcdata", "synth", "--out", out, "--count", "3", "--seed", "3"], env)
    (out / "synth_003_002" / "body.obj").unlink()
    import trimesh

    (out / "box").mkdir()
    trimesh.creation.box(extents=(0.5, 1.7, 0.3)).export(out / "box" / "box.obj")
    (out / "empty").mkdir()
    (out / "empty" / "empty.obj").write_text("# no vertices\n")


def single_machine(work: Path, env) -> Path:
    """The same chain on one machine, every stage over all scans (no --part)."""
    s, r, sh = work / "scans", work / "renders", work / "shards"
    run([PY, "-m", "hcdata", "fit", s, "--keep-going"], env)
    run([PY, "-m", "hcdata", "render", s, "--out", r, "--size", SIZE], env)
    run([PY, "-m", "hcdata", "annotate", "--renders", r, "--auto", "--classical", "--keep-going"], env)
    run([PY, "-m", "hcdata", "labels", "fuse", r, "--keep-going"], env)
    run([PY, "-m", "hcdata", "pack", r, "--out", sh, "--quiet"], env)
    run([PY, "-m", "hcdata", "verify", sh], env)
    return sh


def chain_cmd(work: Path) -> list:
    return [PY, "-m", "hcdata", "cluster", "slurm", work / "scans", "--renders", work / "renders",
            "--shards", work / "shards", "--jobs", work / "slurm", "--submit", "--tasks", "2", "--cpus", "1",
            "--mem", "400M", "--time", "0:20:00", "--args", "annotate=--classical", "--args", f"render=--size {SIZE}",
            "--hcdata", f"{PY} -m hcdata", "--name", "hctest"]


def submit(cmd, env, cwd) -> dict:
    p = run(cmd, env, cwd=cwd)
    ids = {}
    for line in p.stdout.splitlines():
        stage, jid, _ = line.split("\t")
        ids[stage] = jid
    return ids


def wait(env, ids, timeout=400):
    t0 = time.time()
    while time.time() - t0 < timeout:
        p = run(["squeue", "-h", "-j", ",".join(ids), "-t", "PD,R,CG,CF,S", "-o", "%i %T %r"], env, ok=False)
        if (p.returncode == 0 and not p.stdout.strip()) or "Invalid job id" in p.stderr:
            return  # none pending or running (or already purged by slurmctld)
        time.sleep(1)
    raise AssertionError(f"jobs {ids} not done after {timeout} s:\n{p.stdout}")


def logs(work: Path, stage: str) -> list[str]:
    return [p.read_text() for p in sorted((work / "slurm" / "logs").glob(f"{stage}-*.log"))]


def chunk_digests(shards: Path) -> dict:
    """(scan, dataset, view) -> (sha256 of the stored chunk, which ends with HDF5's fletcher32
    checksum, sha256 of the decoded view) for the label and rgb chunks, read with h5py alone."""
    import h5py
    try:
        import hdf5plugin  # noqa: F401  (zstd shards)
    except ImportError:
        pass

    index = json.loads((shards / "index.json").read_text())
    out = {}
    for sid, e in index["scans"].items():
        with h5py.File(shards / e["shard"], "r") as f:
            g = f["scans"][sid]
            for name in ("rgb", "labels"):
                if name not in g:
                    continue
                d = g[name]
                for k in range(d.shape[0]):
                    _, raw = d.id.read_direct_chunk((k,) + (0,) * (d.ndim - 1))
                    out[(sid, name, k)] = (hashlib.sha256(raw).hexdigest(),
                                           hashlib.sha256(np.ascontiguousarray(d[k]).tobytes()).hexdigest())
    return out


def _rendered(texts):
    return sum(int(m) for t in texts for m in re.findall(r"^(\d+) rendered,", t, re.M))


def _packed(texts):
    return sum(int(m) for t in texts for m in re.findall(r"^packed (\d+) scans", t, re.M))


def _fused(texts):  # rows of the fusion table: │ <scan> │ <labelled views> │
    return [m for t in texts for m in re.findall(r"^│ (\S+)\s+│ \d+\s+│", t, re.M)]


def _annotated(texts):
    return [m for t in texts for m in re.findall(r"^wrote \d+ label maps to \S+/(\S+)/labels", t, re.M)]


def _fit(texts, status):
    return [m for t in texts for m in re.findall(rf"^\[\d+/\d+\] (\S+): {status}\b", t, re.M)]


@pytest.fixture(scope="module")
def chain(slurm, tmp_path_factory):
    env = slurm
    base = tmp_path_factory.mktemp("chain")
    make_scans(base / "scans0", env)
    for w in ("ref", "clu"):
        (base / w).mkdir()
        shutil.copytree(base / "scans0", base / w / "scans")
    clu = base / "clu"
    # first submission; one task of the annotate array is cancelled while it waits for render
    ids = submit(chain_cmd(clu), env, cwd=clu)
    assert list(ids) == ["fit", "render", "annotate", "fuse", "pack", "merge", "verify"]
    run(["scancel", f"{ids['annotate']}_1"], env)
    wait(env, list(ids.values()))
    first = {s: len(logs(clu, s)) for s in ids}
    # resubmit the same command: only what is missing runs
    ids2 = submit(chain_cmd(clu), env, cwd=clu)
    wait(env, list(ids2.values()))
    ref = single_machine(base / "ref", env)
    return {"env": env, "clu": clu, "ref": ref, "first": first, "ids": ids, "ids2": ids2}


def test_first_submission_stopped_at_the_cancelled_task(chain):
    first = chain["first"]
    assert first["fit"] == 2 and first["render"] == 2
    assert first["annotate"] == 1  # task 1 was cancelled before it started
    # afterok on an array with a cancelled task: the rest of the chain never ran
    assert first["fuse"] == first["pack"] == first["merge"] == first["verify"] == 0


def test_resubmit_does_nothing_twice(chain):
    clu = chain["clu"]
    fit = logs(clu, "fit")
    assert sorted(_fit(fit, "fitted")) == ["synth_003_002"]          # fitted once, in the first run
    assert sorted(_fit(fit, "refused")) == ["box"]                    # no person: refused once
    assert len(_fit(fit, "failed")) == 2 and set(_fit(fit, "failed")) == {"empty"}  # a bad scan is retried
    assert _rendered(logs(clu, "render")) == 4                        # 3 humans + the box, once each
    ann = _annotated(logs(clu, "annotate"))
    assert sorted(ann) == ["synth_003_000", "synth_003_001", "synth_003_002"]  # each labelled once
    assert any("already labelled by --auto" in t for t in logs(clu, "annotate"))
    assert sorted(_fused(logs(clu, "fuse"))) == ["synth_003_000", "synth_003_001", "synth_003_002"]
    assert _packed(logs(clu, "pack")) == 4
    assert len(logs(clu, "merge")) == 1 and len(logs(clu, "verify")) == 1
    assert re.search(r"^ok: ", logs(clu, "verify")[0], re.M)
    rec = [json.loads(x) for x in (clu / "slurm" / "submitted.jsonl").read_text().splitlines()]
    assert len(rec) == 14 and rec[1]["after"] == [rec[0]["job"]]      # afterok on the one before


def test_merged_shards_verify_and_equal_the_single_machine_run(chain):
    env, clu, ref = chain["env"], chain["clu"], chain["ref"]
    run([PY, "-m", "hcdata", "verify", clu / "shards"], env)
    a = json.loads((clu / "shards" / "index.json").read_text())["scans"]
    b = json.loads((ref / "index.json").read_text())["scans"]
    assert sorted(a) == sorted(b) == ["box", "synth_003_000", "synth_003_001", "synth_003_002"]
    for sid in a:
        assert a[sid]["labelled_views"] == b[sid]["labelled_views"] and a[sid]["passes"] == b[sid]["passes"]
    ca, cb = chunk_digests(clu / "shards"), chunk_digests(ref)
    assert sorted(ca) == sorted(cb)
    n_labels = sum(1 for k in ca if k[1] == "labels")
    assert n_labels == 3 * 36 and sum(1 for k in ca if k[1] == "rgb") == 4 * 36
    diff = [k for k in ca if ca[k] != cb[k]]
    assert not diff, f"{len(diff)} chunks differ, e.g. {diff[:3]}"


def test_train_under_srun_torchrun_two_processes(chain, tmp_path):
    env, clu = chain["env"], chain["clu"]
    run_dir = tmp_path / "run"
    over = ["preset=tiny", "data.resolution=16", "train.stages=[{iters: 2, resolution: 16}]", "data.num_workers=0",
            "train.batch_size=1", "train.log_every=1", "train.ckpt_every=100", "train.val_every=0",
            "train.image_every=0", "train.progress=false", "loss.lpips=0", "data.num_targets=1",
            "data.num_label_views=1", "train.warmup_steps=1"]
    cmd = [PY, "-m", "hcdata", "cluster", "slurm", "--stage", "train", "--shards", clu / "shards", "--run", run_dir,
           "--jobs", tmp_path / "jobs", "--submit", "--procs-per-node", "2", "--cpus", "train=2", "--time", "train=0:15:00",
           "--mem", "train=2G", "--hcmodel", f"{PY} -m hcmodel", "--hcdata", f"{PY} -m hcdata",
           "--torchrun", f"{PY} -m torch.distributed.run", "--name", "hctest",
           *[x for o in over for x in ("--set", o)]]
    ids = submit(cmd, {**env, "OMP_NUM_THREADS": "1"}, cwd=tmp_path)
    wait(env, list(ids.values()))
    log = "\n".join(p.read_text() for p in (tmp_path / "jobs" / "logs").glob("train-*.log"))
    assert "rendezvous" in log, log[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").is_file() else None
    assert summary is not None, log[-4000:]
    assert summary["world_size"] == 2 and summary["step"] == 2 and summary["ranks_in_sync"]


def test_train_under_plain_srun_takes_the_rendezvous_from_slurm(chain, tmp_path):
    """`srun -n 2 hcmodel train` without torchrun: hcmodel/slurm.py gives each Slurm task its
    rank, the world size and the rendezvous (setup_distributed)."""
    env, clu = chain["env"], chain["clu"]
    run_dir = tmp_path / "run"
    over = ["preset=tiny", "data.resolution=16", "'train.stages=[{iters: 1, resolution: 16}]'", "data.num_workers=0",
            "train.batch_size=1", "train.ckpt_every=100", "train.val_every=0", "train.image_every=0",
            "train.progress=false", "loss.lpips=0", "data.num_targets=1", "data.num_label_views=1"]
    wrap = f"srun -n 2 {PY} -m hcmodel train {clu / 'shards'} --out {run_dir} {' '.join(over)}"
    p = run(["sbatch", "--parsable", "-n", "2", "-c", "1", "--mem", "2G", "-t", "10", "-J", "hctest-srun",
             "-o", tmp_path / "srun-%j.log", "--wrap", wrap], {**env, "OMP_NUM_THREADS": "1"})
    wait(env, [p.stdout.strip().split(";")[0]])
    log = "\n".join(x.read_text() for x in tmp_path.glob("srun-*.log"))
    assert (run_dir / "summary.json").is_file(), log[-4000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["step"] == 1 and summary["ranks_in_sync"]
