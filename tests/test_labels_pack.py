"""hcdata pack --labels: which label set goes into the shards, and the manifest says so."""
import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from _fake_renders import write_scan

from hcdata import format as fmt
from hcdata.cli import app
from hcdata.shards import open_shards, read_index
from hcdata.shards.pack import pack
from hcdata.shards.verify import verify


@pytest.fixture
def renders(tmp_path):
    """a: labels/ (no record) + labels_fused/ for every view; b: labels/ from annotate --auto;
    c: labels/ from an interactive session."""
    root = tmp_path / "renders"
    for sid in ("a", "b", "c"):
        write_scan(root, sid, n_views=6, n_labelled=2)
    rng = np.random.default_rng(0)
    views = [c["name"] for c in json.loads((root / "a" / fmt.META_FILE).read_text())["cameras"]]
    for v in views:  # fused maps differ from labels/ so that the shards show which was packed
        fmt.write_png(root / "a" / fmt.FUSED_LABELS_DIR / f"{v}.png", rng.integers(0, 28, (32, 32), dtype=np.uint8))
    fmt.atomic_write_json(root / "b" / "annotation" / "record.json", {"mode": "auto (body prior only)"})
    fmt.atomic_write_json(root / "c" / "annotation" / "record.json", {"label_source": "manual"})
    return root


def packed_labels(out, sid):
    ss = open_shards(out)
    return ss.info(sid), ss.labels(sid)


def folder_maps(scan_dir, sub, views):
    return np.stack([fmt.read_png(scan_dir / sub / f"{v}.png") for v in views])


def test_default_packs_fused_when_present(renders, tmp_path):
    pack(renders, tmp_path / "sh", progress=False)
    index = read_index(tmp_path / "sh")
    assert {s: e["label_source"] for s, e in index["scans"].items()} == {"a": "fused", "b": "auto", "c": "manual"}
    info, lab = packed_labels(tmp_path / "sh", "a")
    assert len(info["labelled_views"]) == 6  # all views of the fused set
    assert np.array_equal(lab, folder_maps(renders / "a", fmt.FUSED_LABELS_DIR, info["labelled_views"]))
    info, lab = packed_labels(tmp_path / "sh", "b")
    assert np.array_equal(lab, folder_maps(renders / "b", fmt.LABELS_DIR, info["labelled_views"]))
    assert [str(p) for p in verify(tmp_path / "sh")] == []


@pytest.mark.parametrize("choice, packed", [("fused", {"a"}), ("manual", {"c"}), ("auto", {"b"})])
def test_explicit_choice_packs_only_scans_that_have_it(renders, tmp_path, choice, packed):
    report = pack(renders, tmp_path / "sh", progress=False, labels=choice)
    index = read_index(tmp_path / "sh")
    assert set(index["scans"]) == packed
    assert {s for s, _ in report.invalid} == {"a", "b", "c"} - packed
    sid = next(iter(packed))
    want = {"fused": fmt.FUSED_LABELS_DIR}.get(choice, fmt.LABELS_DIR)
    info, lab = packed_labels(tmp_path / "sh", sid)
    assert index["scans"][sid]["label_source"] == choice
    assert np.array_equal(lab, folder_maps(renders / sid, want, info["labelled_views"]))


def test_manual_on_labels_from_annotate_auto_names_the_record(renders, tmp_path):
    report = pack(renders, tmp_path / "sh", progress=False, labels="manual")
    reason = dict(report.invalid)["b"]
    assert "annotation/record.json" in reason and "auto" in reason


def test_cli_pack_labels_option(renders, tmp_path):
    shutil.rmtree(renders / "a" / fmt.FUSED_LABELS_DIR)
    r = CliRunner().invoke(app, ["pack", str(renders), "-o", str(tmp_path / "sh"), "--labels", "auto", "-q"])
    assert r.exit_code == 0, r.output
    assert set(json.loads((tmp_path / "sh" / "index.json").read_text())["scans"]) == {"b"}
    r = CliRunner().invoke(app, ["pack", str(renders), "-o", str(tmp_path / "sh2"), "--labels", "best"])
    assert r.exit_code == 2 and "expected one of" in r.output


def test_trainer_draws_k_s_labelled_views_from_all_fused_views(renders, tmp_path):
    """With fused labels every view is labelled: the CE's k_s views come from all of them."""
    from hcmodel.config import tiny_config
    from hcmodel.data import ShardViews

    pack(renders, tmp_path / "sh", progress=False, val_ratio=0.0)
    cfg = tiny_config(["data.num_label_views=2", "data.k_v=1"])
    ds = ShardViews(tmp_path / "sh", "train", cfg, 16)
    k = ds.scan_ids.index("a")
    drawn = set()
    for epoch in range(60):
        _, inputs, targets, use = ds.plan((k, epoch))
        lab = [t for t, u in zip(targets, use) if u]
        assert len(lab) == 2 and not set(lab) & set(inputs)
        drawn |= set(lab)
    assert drawn == set(range(6))  # every view serves as a labelled target
    sample = ds[(k, 0)]
    assert (sample["target_labels"][-2:] != 255).all()  # fused maps label every pixel
