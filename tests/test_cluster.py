"""`hcdata cluster` without a cluster: the scripts (checked by running their shell lines in bash
with a job array's environment), submission through a stand-in sbatch that records what it
was asked, the shares of --part, the resume checks, the lock checks, and hcmodel's rendezvous
from a Slurm environment. The same chain on a real Slurm: tests/test_cluster_slurm.py."""
from __future__ import annotations

import errno
import fcntl
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from hcdata.cli import app
from hcdata.cluster import fscheck

ROOT = Path(__file__).resolve().parents[1]


def dry(tmp_path, *args):
    r = CliRunner().invoke(app, ["cluster", "slurm", str(tmp_path / "scans"), "--renders", str(tmp_path / "r"),
                                 "--shards", str(tmp_path / "s"), "--dry-run", *args])
    assert r.exit_code == 0, r.output
    scripts = re.split(r"^# ---- ", r.stdout, flags=re.M)[1:]
    return {s.split()[0]: s.split("\n", 1)[1] for s in scripts}


def test_dry_run_writes_one_array_per_stage_with_the_options(tmp_path):
    s = dry(tmp_path, "--tasks", "3", "--tasks", "render=5", "--cpus", "fit=4", "--time", "pack=0:30:00",
            "--partition", "cpu", "--account", "lab", "--qos", "low", "--sbatch", "--constraint=avx2",
            "--setup", "source /opt/hc/.venv/bin/activate", "--args", "render=--size 256")
    assert list(s) == ["fit", "render", "annotate", "fuse", "pack", "merge", "verify"]
    for st, text in s.items():
        head = [line for line in text.splitlines() if line.startswith("#SBATCH")]
        assert "#SBATCH --partition=cpu" in head and "#SBATCH --account=lab" in head and "#SBATCH --qos=low"
        assert "#SBATCH --constraint=avx2" in head and "#SBATCH --kill-on-invalid-dep=yes" in head
        assert "source /opt/hc/.venv/bin/activate" in text
        n = {"render": 5, "merge": None, "verify": None}.get(st, 3)
        if n is None:
            assert not any(h.startswith("#SBATCH --array") for h in head)
            assert f"{st}-%j.log" in text
        else:
            assert f"#SBATCH --array=0-{n - 1}" in head and f"/logs/{st}-%A_%a.log" in text  # a log per task
    assert "#SBATCH --cpus-per-task=4" in s["fit"] and "#SBATCH --time=0:30:00" in s["pack"]
    assert re.search(r"^\S*hcdata render \S+ --out \S+ --part \"\$PART\" --workers 2 --size 256$", s["render"], re.M)
    assert "hcdata annotate --renders" in s["annotate"] and "--auto --part \"$PART\" --skip-done --keep-going" in s["annotate"]
    assert "hcdata labels fuse" in s["fuse"] and "--skip-done" in s["fuse"]
    assert "hcdata pack --merge --out" in s["merge"] and "hcdata verify" in s["verify"]


def test_each_array_task_gets_its_own_share(tmp_path):
    """Run the PART line of the render script in bash as tasks 0..n-1 of the array would."""
    text = dry(tmp_path, "--tasks", "4")["render"]
    part_line = next(line for line in text.splitlines() if line.startswith("PART="))
    got = []
    for k in range(4):
        env = {"PATH": os.environ["PATH"], "SLURM_ARRAY_TASK_ID": str(k), "SLURM_ARRAY_TASK_COUNT": "4"}
        p = subprocess.run(["bash", "-c", f"{part_line}; echo $PART"], env=env, capture_output=True, text=True)
        got.append(p.stdout.strip())
    assert got == ["0/4", "1/4", "2/4", "3/4"]
    # one task resubmitted alone (sbatch --array=2) keeps its share: N is in the script
    env = {"PATH": os.environ["PATH"], "SLURM_ARRAY_TASK_ID": "2", "SLURM_ARRAY_TASK_COUNT": "1"}
    p = subprocess.run(["bash", "-c", f"{part_line}; echo $PART"], env=env, capture_output=True, text=True)
    assert p.stdout.strip() == "2/4"


def test_share_takes_every_scan_once():
    from hcdata.cli.common import share

    items = [Path(f"r/s{i:02d}") for i in (5, 1, 9, 3, 7, 0, 2)]
    shares = [share(items, (k, 3)) for k in range(3)]
    # sorted: s00 s01 s02 s03 s05 s07 s09; share k takes positions k, k+3, ...
    assert [p.name for p in shares[0]] == ["s00", "s03", "s09"]
    assert [p.name for p in shares[1]] == ["s01", "s05"] and [p.name for p in shares[2]] == ["s02", "s07"]
    assert share(items, None) == items


def test_submit_chains_afterok_and_prints_ids(tmp_path, monkeypatch):
    """A stand-in sbatch on PATH: records its arguments, answers like --parsable."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    rec = tmp_path / "calls.txt"
    (bin_dir / "sbatch").write_text(
        "#!/bin/bash\necho \"$*\" >> %s\nn=$(wc -l < %s)\necho $((100 + n))\";cl\"\n" % (rec, rec))
    (bin_dir / "sbatch").chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}:{os.environ['PATH']}")
    (tmp_path / "scans").mkdir()
    r = CliRunner().invoke(app, ["cluster", "slurm", str(tmp_path / "scans"), "--renders", str(tmp_path / "r"),
                                 "--shards", str(tmp_path / "s"), "--jobs", str(tmp_path / "jobs"), "--submit",
                                 "--after", "77"])
    assert r.exit_code == 0, r.output
    lines = [line.split("\t") for line in r.stdout.splitlines()]
    assert [x[0] for x in lines] == ["fit", "render", "annotate", "fuse", "pack", "merge", "verify"]
    assert [x[1] for x in lines] == [str(101 + k) for k in range(7)]
    calls = rec.read_text().splitlines()
    assert calls[0].startswith("--parsable --dependency=afterok:77 ")
    for k in range(1, 7):
        assert calls[k].startswith(f"--parsable --dependency=afterok:{100 + k} "), calls[k]
        assert calls[k].endswith(f"{k:02d}-{lines[k][0]}.sbatch")
    assert (tmp_path / "jobs" / "logs").is_dir() and (tmp_path / "r").is_dir()
    assert len((tmp_path / "jobs" / "submitted.jsonl").read_text().splitlines()) == 7


def test_bad_options_are_one_line(tmp_path):
    for args, msg in ((["--time", "soon"], "not a Slurm time"), (["--stage", "paint"], "not a stage"),
                      (["--partition", "a b"], "letters, digits"), (["--tasks", "x=2"], "unknown stage"),
                      (["--stage", "train"], "needs --run")):
        r = CliRunner().invoke(app, ["cluster", "slurm", str(tmp_path), "--dry-run", *args])
        assert r.exit_code == 2 and msg in r.output and "Traceback" not in r.output, (args, r.output)
    r = CliRunner().invoke(app, ["cluster", "slurm", str(tmp_path)])
    assert r.exit_code == 2 and "--dry-run" in r.output


def test_train_script_takes_the_rendezvous_from_slurm(tmp_path):
    r = CliRunner().invoke(app, ["cluster", "slurm", "--stage", "train", "--shards", str(tmp_path / "s"),
                                 "--run", str(tmp_path / "run"), "--nodes", "4", "--procs-per-node", "8",
                                 "--gpus-per-node", "8", "--dry-run", "--set", "train.lr=1e-4"])
    assert r.exit_code == 0, r.output
    t = r.stdout
    assert "#SBATCH --nodes=4" in t and "#SBATCH --ntasks-per-node=1" in t and "#SBATCH --gpus-per-node=8" in t
    # the shell lines that compute the rendezvous, run with a 4-node allocation's environment
    lines = [line for line in t.splitlines() if line.startswith("export MASTER_")]
    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "scontrol").write_text("#!/bin/bash\n[ \"$1 $2 $3\" = 'show hostnames gpu[07-09,12]' ] && "
                                   "printf 'gpu07\\ngpu08\\ngpu09\\ngpu12\\n'\n")
    (fake / "scontrol").chmod(0o755)
    env = {"PATH": f"{fake}:{os.environ['PATH']}", "SLURM_JOB_NODELIST": "gpu[07-09,12]", "SLURM_JOB_ID": "123456"}
    p = subprocess.run(["bash", "-c", "; ".join(lines) + "; echo $MASTER_ADDR $MASTER_PORT"], env=env,
                       capture_output=True, text=True)
    assert p.stdout.split() == ["gpu07", str(20000 + 123456 % 20000)]
    srun = next(line for line in t.splitlines() if line.startswith("srun "))
    assert "--nproc_per_node=8" in srun and '--node_rank="$SLURM_NODEID"' in srun and "train.lr=1e-4" in srun
    assert srun.startswith("srun --ntasks-per-node=1 ") and "bash -c '" in srun  # NODEID expands per node


def test_hcmodel_rendezvous_from_a_slurm_step(monkeypatch):
    from hcmodel import slurm

    monkeypatch.setattr(slurm.shutil, "which", lambda name: None)  # no scontrol: the parser
    assert slurm.first_host("gpu[003-005,9],cpu1") == "gpu003"
    assert slurm.first_host("node7") == "node7" and slurm.first_host("a[10-11],b[1-2]") == "a10"
    env = {"SLURM_STEP_NUM_TASKS": "4", "SLURM_PROCID": "3", "SLURM_LOCALID": "1", "SLURM_JOB_ID": "98765",
           "SLURM_JOB_NODELIST": "n[01-02]", "SLURM_NTASKS": "4"}
    assert slurm.rendezvous(env) == {"RANK": "3", "WORLD_SIZE": "4", "LOCAL_RANK": "1", "MASTER_ADDR": "n01",
                                     "MASTER_PORT": str(20000 + 98765 % 20000)}
    assert slurm.rendezvous({**env, "WORLD_SIZE": "8"}) is None      # under torchrun: torchrun's
    assert slurm.rendezvous({**env, "SLURM_STEP_NUM_TASKS": "1"}) is None
    del env["SLURM_STEP_NUM_TASKS"]
    assert slurm.rendezvous(env) is None                               # the batch script, not a step


MOUNTINFO = """\
22 1 8:1 / / rw,relatime shared:1 - ext4 /dev/sda1 rw
40 22 0:40 / /nfs/home rw,relatime shared:2 - nfs4 srv:/home rw,vers=4.2,local_lock=none,addr=10.0.0.1
41 22 0:41 / /nfs/old rw,relatime shared:3 - nfs srv:/old rw,vers=3,nolock,addr=10.0.0.1
42 22 0:42 / /nfs/loc rw shared:4 - nfs4 srv:/loc rw,vers=4.1,local_lock=flock
43 22 0:43 / /lustre rw shared:5 - lustre 10.0.0.2@tcp:/fs rw,flock,lazystatfs
44 22 0:44 / /lustre2 rw shared:6 - lustre 10.0.0.2@tcp:/fs2 rw,localflock
45 22 0:45 / /lustre3 rw shared:7 - lustre 10.0.0.2@tcp:/fs3 rw,lazystatfs
46 22 0:46 / /my\\040data rw - nfs4 srv:/d rw,local_lock=all
"""


def test_mount_rules():
    mounts = fscheck.parse_mountinfo(MOUNTINFO)
    want = {"/home/x": None, "/nfs/home/u/scans": None, "/nfs/old/a": "nolock", "/nfs/loc/a": "local_lock=flock",
            "/lustre/proj/renders": None, "/lustre2/p": "localflock", "/lustre3/p": None,  # noflock: the probe finds ENOSYS
            "/my data/x": "local_lock=all"}
    for path, why in want.items():
        m = fscheck.mount_of(Path(path), mounts)
        got = fscheck.mount_problem(m)
        assert (got is None) if why is None else (why in got), (path, m, got)


def test_flock_probe(tmp_path, monkeypatch):
    assert fscheck.check_folder(tmp_path, hdf5=True, mounts=[]) == []
    assert list(tmp_path.iterdir()) == []                              # probes removed
    monkeypatch.setattr(fscheck.fcntl, "flock", lambda fd, op: None)   # a flock that excludes nothing
    p = fscheck.check_folder(tmp_path, mounts=[])
    assert len(p) == 1 and p[0].startswith(f"{tmp_path}: ") and "does not exclude" in p[0]

    def nosys(fd, op):
        raise OSError(errno.ENOSYS, "Function not implemented")
    monkeypatch.setattr(fscheck.fcntl, "flock", nosys)                 # Lustre without -o flock
    p = fscheck.check_folder(tmp_path, mounts=[])
    assert len(p) == 1 and "flock does not work here (ENOSYS" in p[0]
    r = CliRunner().invoke(app, ["cluster", "check-fs", str(tmp_path)])
    assert r.exit_code == 1 and r.output.count("\n") == 1 and str(tmp_path) in r.output


def test_submit_refuses_a_folder_whose_locks_do_not_hold(tmp_path, monkeypatch):
    monkeypatch.setattr(fscheck.fcntl, "flock", lambda fd, op: None)
    monkeypatch.setenv("PATH", str(tmp_path / "nobin"))  # sbatch is never reached
    (tmp_path / "scans").mkdir()
    r = CliRunner().invoke(app, ["cluster", "slurm", str(tmp_path / "scans"), "--renders", str(tmp_path / "r"),
                                 "--shards", str(tmp_path / "s"), "--jobs", str(tmp_path / "j"), "--submit"])
    assert r.exit_code == 2 and "does not exclude" in r.output and r.output.count("\n") == 1
    assert fcntl.flock is not None


def test_probes_of_two_tasks_at_once_do_not_collide(tmp_path):
    """Tasks of one array check the same folder at the same moment: a probe another task holds
    must not read as a broken flock (a shared probe name did, under the real Slurm)."""
    names = {fscheck.probe_name() for _ in range(20)} | {fscheck.probe_name(".h5")}
    assert len(names) == 21 and all(n.startswith(fscheck.PROBE) for n in names)
    # another task's probe, held while this one probes (under the bare prefix and a full name)
    fds = []
    for name in (fscheck.PROBE, fscheck.probe_name(), fscheck.PROBE + ".h5"):
        fds.append(os.open(tmp_path / name, os.O_RDWR | os.O_CREAT))
        fcntl.flock(fds[-1], fcntl.LOCK_EX)
    try:
        assert fscheck.check_folder(tmp_path, hdf5=True, mounts=[]) == []
    finally:
        for fd in fds:
            os.close(fd)


def test_hdf5_probe_reports_a_locking_failure(tmp_path, monkeypatch):
    import h5py

    def refuse(*a, **k):
        raise OSError("Unable to synchronously open file (unable to lock file, errno = 38)")
    monkeypatch.setattr(h5py, "File", refuse)
    p = fscheck.check_folder(tmp_path, hdf5=True, mounts=[])
    assert len(p) == 1 and "HDF5 cannot lock files here" in p[0] and "errno = 38" in p[0]


def test_annotate_auto_part_and_skip_done(tmp_path):
    from _annot_fixtures import make_toy_scan

    from annotate.cli import main  # noqa: F401  (the command under test is registered in hcdata.cli)

    renders = tmp_path / "renders"
    for sid in ("a", "b", "c"):
        make_toy_scan(renders, sid, size=32)
    base = ["annotate", "--renders", str(renders), "--auto", "--classical", "--views", "all"]
    r0 = CliRunner().invoke(app, base + ["--part", "0/2", "--skip-done"])
    assert r0.exit_code == 0, r0.output
    assert (renders / "a" / "labels").is_dir() and (renders / "c" / "labels").is_dir()
    assert not (renders / "b" / "labels").exists()                     # a, c | b
    r1 = CliRunner().invoke(app, base + ["--skip-done"])
    assert r1.exit_code == 0, r1.output
    assert "a: already labelled by --auto" in r1.output and "c: already labelled" in r1.output
    assert (renders / "b" / "labels").is_dir() and r1.output.count("wrote ") == 1
    # a re-render (meta.json newer than the record) makes a scan due again
    st = (renders / "a" / "meta.json").stat()
    os.utime(renders / "a" / "annotation" / "record.json", ns=(st.st_atime_ns, st.st_mtime_ns - 10 ** 9))
    r2 = CliRunner().invoke(app, base + ["--skip-done"])
    assert r2.output.count("wrote ") == 1 and "/a/labels" in r2.output.replace(os.sep, "/")
    # a resubmitted task whose share is all done: nothing to label is success, not "none labelled"
    r3 = CliRunner().invoke(app, base + ["--part", "0/2", "--skip-done"])
    assert r3.exit_code == 0 and r3.output.count("wrote ") == 0, r3.output
    # a share holding only a scan without a body prior: exit 1, unless --keep-going (job arrays)
    d = make_toy_scan(renders, "d", size=32)
    meta = json.loads((d / "meta.json").read_text())
    meta["passes"] = [p for p in meta["passes"] if p != "parts"]
    (d / "meta.json").write_text(json.dumps(meta))
    r4 = CliRunner().invoke(app, base + ["--part", "3/4"])
    assert r4.exit_code == 1 and "skipped d: no body prior" in r4.output, r4.output
    r5 = CliRunner().invoke(app, base + ["--part", "3/4", "--keep-going"])
    assert r5.exit_code == 0 and "skipped d: no body prior" in r5.output


def test_fused_up_to_date(tmp_path):
    from hcdata.labels.done import fused_up_to_date

    d = tmp_path / "s"
    (d / "labels").mkdir(parents=True)
    (d / "labels_fused").mkdir()
    (d / "annotation").mkdir()
    (d / "labels" / "full_000.png").write_bytes(b"x")
    assert not fused_up_to_date(d)                                      # no fusion.json yet
    rec = d / "annotation" / "fusion.json"
    rec.write_text(json.dumps({"input": "labels"}))
    t = (d / "labels" / "full_000.png").stat().st_mtime_ns
    os.utime(rec, ns=(t, t + 10 ** 9))
    assert fused_up_to_date(d) and not fused_up_to_date(d, "labels_manual")
    os.utime(d / "labels" / "full_000.png", ns=(t, t + 2 * 10 ** 9))    # a label changed since
    assert not fused_up_to_date(d)


def test_tool_refuses_without_arguments():
    p = subprocess.run(["bash", str(ROOT / "tools" / "slurm_local.sh")], capture_output=True, text=True)
    assert p.returncode == 2 and "usage" in p.stderr
    assert sys.executable


def test_fit_keep_going_lists_a_bad_scan_and_exits_0(tmp_path):
    (tmp_path / "s" / "empty").mkdir(parents=True)
    (tmp_path / "s" / "empty" / "empty.obj").write_text("# no vertices\n")
    r = CliRunner().invoke(app, ["fit", str(tmp_path / "s")])
    assert r.exit_code == 1 and "empty: failed" in r.output
    r = CliRunner().invoke(app, ["fit", str(tmp_path / "s"), "--keep-going"])
    assert r.exit_code == 0 and "empty: failed" in r.output and "1 failed" in r.output
