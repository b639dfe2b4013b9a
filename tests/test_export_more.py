"""Issue 24, items 4-7: all.csv that TD's pandas lookup accepts (--merge-all-csv), one split
(--split), what an export says it did (counts, --include-low-quality, the progress bar), the
loader (a torch Dataset with dict items, transform, synset selection, split names) and the
dataset card of consolidate and export. Small synthetic datasets on the R=16 quartet grid."""
from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from tetrapipe.flows.cli import app
from tetrapipe.flows.progress import Bar, progress_bar
from tetrapipe.pipeline import dataset as ds
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline import store
from tetrapipe.pipeline.card import SHAPENET_TERMS_URL, build_command
from tetrapipe.pipeline.export import td, td_export
from tetrapipe.pipeline.grid import grid_meta, make_grid

pd = pytest.importorskip("pandas")
R = 16
cli = CliRunner()


def make_dataset(out: Path, shapes, *, failed=(), build_info=True) -> Path:
    """shapes: (synset, model_id, split or '', fscore). Records on make_grid(16, 'quartet')."""
    grid = make_grid(R, boundary="quartet")
    v = grid.vertices.astype(np.float64)
    rng = np.random.default_rng(1)
    for i, (synset, model_id, split, fscore) in enumerate(shapes):
        sdf = np.where(np.linalg.norm(v, axis=1) < 0.3 + 0.05 * i, -1.0, 1.0).astype(np.float32)
        deform = rng.uniform(-0.4, 0.4, (len(v), 3)).astype(np.float32)
        color = rng.uniform(0, 1, (len(v), 3)).astype(np.float32)
        key = f"k-{synset}-{model_id}"
        store.write_record(mf.record_folder(out, synset, model_id), sdf=sdf, deform=deform,
                           color=color, meta={"key": key, "grid": grid_meta(grid),
                                              "metrics": {"fscore_h": fscore, "chamfer_l1": 0.001 * (i + 1)},
                                              "config": {"deform_bound2": 2.0}})
        mf.Manifest(out).append({"synset": synset, "model_id": model_id, "status": "done",
                                 "record_key": key, "split": split})
    for synset, model_id in failed:
        mf.Manifest(out).append({"synset": synset, "model_id": model_id, "status": "failed"})
    if build_info:
        mf.write_build_info(out, {
            "source": "/data/ShapeNetCore.v2", "out": str(out), "preset": "fast",
            "synsets": ["airplane"], "split_csv": "/data/all.csv", "config_hash": "cafe1234",
            "grid": grid_meta(grid), "grid_hash": grid.hash, "resolution": R,
            "quality": {"minimum": {"fscore_h": 0.9}, "maximum": {}}, "state": "finished",
            "started_at": "2026-12-22T00:00:00+00:00", "finished_at": "2026-12-22T01:00:00+00:00"})
    return out


SHAPES = [("02691156", "1a04e3eab45ca15dd86060f189eb133", "train", 0.99),
          ("02691156", "2b1b3eab45ca15dd86060f189eb1330", "val", 0.98),
          ("02691156", "3c04e3eab45ca15dd86060f189eb133", "train", 0.5),     # low quality
          ("03790512", "4d04e3eab45ca15dd86060f189eb133", "test", 0.97),
          ("03790512", "5e04e3eab45ca15dd86060f189eb133", "train", 0.96)]


@pytest.fixture()
def dataset(tmp_path):
    return make_dataset(tmp_path / "out", SHAPES, failed=[("02691156", "broken")])


def _ids(dest: Path) -> list[str]:
    return sorted(p.parts[-3] for p in dest.glob("*/*/mesh_data/sample.pth"))


# --------------------------------------------------------------------------- item 4: all.csv
def test_merge_all_csv_appends_without_duplicates_and_pandas_finds_every_id(dataset, tmp_path):
    lib = tmp_path / "TetraDiffusion" / "lib"
    lib.mkdir(parents=True)
    head = ("id,synsetId,subSynsetId,modelId,split\n"
            "000772,02691156,02690373,521eab9363fdc2a07209009cfb89d4bd,test\n"
            "000773,02691156,02690373,1a04e3eab45ca15dd86060f189eb133,train\n"     # ours, same
            "000774,03790512,03790512,4d04e3eab45ca15dd86060f189eb133,train\n")    # ours, other split
    (lib / "all.csv").write_text(head)
    dest = tmp_path / "td"
    r = cli.invoke(app, ["export", str(dataset), str(dest), "--merge-all-csv",
                         str(lib / "all.csv"), "--no-progress", "--json"])
    assert r.exit_code == 0, r.output
    text = (lib / "all.csv").read_text()
    assert text.startswith(head)                              # the file's rows untouched
    df = pd.read_csv(lib / "all.csv")
    assert df["modelId"].is_unique
    for model_id in _ids(dest):                               # TD's assert, for every sample
        assert model_id in df["modelId"].values
    doc = json.loads(r.stdout)
    m = doc["all_csv_merge"]
    assert (m["appended"], m["already_present"], len(m["conflicts"])) == (2, 1, 1)
    assert m["conflicts"][0]["modelId"] == "4d04e3eab45ca15dd86060f189eb133"
    assert "the file's row is kept" in r.stderr
    new_ids = df["id"].tolist()[3:]
    assert new_ids == [775, 776]                             # ids count on from the file's
    again = cli.invoke(app, ["export", str(dataset), str(dest), "--merge-all-csv",
                             str(lib / "all.csv"), "--no-progress"])
    assert again.exit_code == 0 and (lib / "all.csv").read_text() == text   # idempotent


def test_numeric_model_ids_are_refused_before_anything_is_written(tmp_path):
    out = make_dataset(tmp_path / "out", [("02691156", "123", "train", 0.99),
                                          ("02691156", "0456", "train", 0.99)])
    dest = tmp_path / "td"
    r = cli.invoke(app, ["export", str(out), str(dest), "--no-progress"])
    assert r.exit_code == 2 and "pandas" in r.stderr and "'0456'" in r.stderr
    assert not dest.exists()
    # the same ids merged into an all.csv that also holds words: pandas keeps them text
    lib = tmp_path / "all.csv"
    lib.write_text("id,synsetId,subSynsetId,modelId,split\n0,02691156,02691156,abcdef,train\n")
    plan = td.plan_all_csv_merge(lib, [("02691156", "123", "train"), ("02691156", "0456", "train")])
    lib.write_text(plan.text)
    df = pd.read_csv(lib)
    assert "123" in df["modelId"].values and "0456" in df["modelId"].values
    # a missing-value word is NaN in any column
    with pytest.raises(td.TDError, match="missing value"):
        td.plan_all_csv_merge(lib, [("02691156", "null", "train")])


def test_non_shapenet_synsets_are_named_in_a_warning(tmp_path):
    out = make_dataset(tmp_path / "out", [("pymeshlab", "bunny", "train", 0.99),
                                          ("02691156", "plane", "train", 0.99)])
    r = cli.invoke(app, ["export", str(out), str(tmp_path / "td"), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "warning: synset ids that are not ShapeNet synsets: pymeshlab" in r.stderr
    assert "02691156" not in r.stderr.split("warning:")[1]


def test_split_exports_one_split_and_names_the_splits_present(dataset, tmp_path):
    dest = tmp_path / "td"
    r = cli.invoke(app, ["export", str(dataset), str(dest), "--split", "train", "--no-progress"])
    assert r.exit_code == 0, r.output
    assert _ids(dest) == ["1a04e3eab45ca15dd86060f189eb133", "5e04e3eab45ca15dd86060f189eb133"]
    assert set(pd.read_csv(dest / "all.csv")["split"]) == {"train"}
    assert "1 low quality" in r.stderr                        # the train split's low one
    r = cli.invoke(app, ["export", str(dataset), str(tmp_path / "t2"), "--split", "holdout",
                         "--no-progress"])
    assert r.exit_code == 2
    assert "no split 'holdout'" in r.stderr and "test (1), train (3), val (1)" in r.stderr
    assert not (tmp_path / "t2").exists()


# ------------------------------------------------------------------------ item 5: counts, bar
def test_export_says_what_it_wrote_and_skipped(dataset, tmp_path):
    r = cli.invoke(app, ["export", str(dataset), str(tmp_path / "a"), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "4 samples written" in r.stderr and "test 1, train 2, val 1" in r.stderr
    assert "skipped: 1 low quality (--include-low-quality keeps them), 1 failed" in r.stderr
    r = cli.invoke(app, ["export", str(dataset), str(tmp_path / "b"), "--include-low-quality",
                         "--no-progress", "--json"])
    doc = json.loads(r.stdout)
    assert (doc["written"], doc["skipped_low_quality"], doc["skipped_failed"],
            doc["low_quality_included"]) == (5, 0, 1, 1)
    assert "5 samples written" in r.stderr and "1 of them low quality" in r.stderr
    assert len(_ids(tmp_path / "b")) == 5


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_bar_only_on_a_terminal_and_not_with_no_progress():
    plain = io.StringIO()
    with progress_bar("export", True, plain) as bar:
        bar.update(1, 2)
    assert plain.getvalue() == "" and not bar.enabled
    tty = _Tty()
    with progress_bar("export", True, tty) as bar:
        for i in range(3):
            bar.update(i + 1, 3)
    assert "export" in tty.getvalue() and "3/3" in tty.getvalue()
    off = _Tty()
    with progress_bar("export", False, off) as bar:
        bar.update(1, 1)
    assert off.getvalue() == "" and not Bar("x", False, off).enabled


def test_progress_callbacks_of_export_consolidate_import(dataset, tmp_path):
    seen = []
    td_export.export_td(dataset, tmp_path / "td", progress=lambda d, n: seen.append((d, n)))
    assert seen == [(1, 4), (2, 4), (3, 4), (4, 4)]
    stages = []
    ds.consolidate(dataset, progress=lambda st, d, n: stages.append((st, d, n)))
    assert stages[-1] == ("write", 4, 4) and ("check", 6, 6) in stages
    grid_file = tmp_path / "td" / "tetrahedra" / "16" / "16_tets.npz"
    got = []
    td.import_td(tmp_path / "td", tmp_path / "back", grid_file, progress=lambda d, n: got.append((d, n)))
    assert got[0] == (0, 4) and got[-1] == (4, 4)


# ------------------------------------------------------------------------ item 6: the loader
def test_tetdataset_is_a_torch_dataset_with_dict_items_transform_and_synsets(dataset):
    ds.consolidate(dataset)
    base = ds.TetDataset(dataset, "train")
    assert isinstance(base, torch.utils.data.Dataset)
    assert isinstance(base[0], torch.Tensor) and base[0].shape == (base.num_vertices, 7)
    d = ds.TetDataset(dataset, "train", item="dict")
    it = d[0]
    assert set(it) >= {"sdf", "deform", "color", "synset", "label", "model_id", "split"}
    assert it["sdf"].shape == (d.num_vertices,) and it["deform"].shape == (d.num_vertices, 3)
    assert torch.equal(torch.cat([it["sdf"][:, None], it["deform"], it["color"]], 1), base[0])
    assert (it["synset"], it["split"], it["model_id"]) == ("02691156", "train",
                                                          "1a04e3eab45ca15dd86060f189eb133")
    assert d.classes == ["02691156", "03790512"] and it["label"] == 0
    bikes = ds.TetDataset(dataset, "train", item="dict", synsets=["motorbike"])
    assert len(bikes) == 1 and bikes[0]["synset"] == "03790512" and bikes[0]["label"] == 0
    both = ds.TetDataset(dataset, "test", item="dict", synsets="motorcycle,02691156")
    assert both.classes == ["03790512", "02691156"] and both[0]["label"] == 0
    # the same label in every split without a selection
    assert ds.TetDataset(dataset, "test", item="dict")[0]["label"] == 1
    # blocks / array follow the selection
    np.testing.assert_array_equal(bikes.array[0], bikes.raw(0))
    assert [lo for lo, _ in bikes.blocks()] == [0]
    with pytest.raises(ValueError, match="chair"):
        ds.TetDataset(dataset, "train", synsets=["chair"])
    t = ds.TetDataset(dataset, "train", transform=lambda x: x[:, 0].sum())
    assert t[1] == base[1][:, 0].sum()
    batch = next(iter(torch.utils.data.DataLoader(d, batch_size=2)))
    assert batch["sdf"].shape == (2, d.num_vertices) and len(batch["model_id"]) == 2


def test_missing_split_lists_the_splits_present(tmp_path):
    out = make_dataset(tmp_path / "out", [("02691156", "a1", "", 0.99),
                                          ("02691156", "b2", "", 0.99)])
    ds.consolidate(out)
    with pytest.raises(KeyError) as err:
        ds.TetDataset(out, "train")
    msg = str(err.value)
    assert "no split 'train'" in msg and "all (2)" in msg and "no split CSV" in msg
    assert len(ds.TetDataset(out, "all")) == 2
    # export agrees: the same names, 'all' written as 'train' in TD's all.csv, and said so
    r = cli.invoke(app, ["export", str(out), str(tmp_path / "td"), "--split", "train",
                         "--no-progress"])
    assert r.exit_code == 2 and "splits present: all (2)" in r.stderr
    res = td_export.export_td(out, tmp_path / "td", split="all")
    assert len(res) == 2 and res.summary["renamed_splits"] == ["all"]
    assert set(pd.read_csv(tmp_path / "td" / "all.csv")["split"]) == {"train"}
    assert "written as 'train'" in (tmp_path / "td" / "README.md").read_text()


# ------------------------------------------------------------------------- item 7: the card
def test_consolidate_and_export_write_a_dataset_card(dataset, tmp_path):
    r = cli.invoke(app, ["consolidate", str(dataset), "--no-progress"])
    assert r.exit_code == 0, r.output
    card = (dataset / "consolidated" / "README.md").read_text()
    grid_hash = mf.read_build_info(dataset)["grid_hash"]
    for needle in (SHAPENET_TERMS_URL, "non-commercial", "cafe1234", grid_hash,
                   "tetrapipe build /data/ShapeNetCore.v2", "--boundary quartet",
                   "--split-csv /data/all.csv", "| split | 02691156 | 03790512 | total |",
                   "| train | 1 | 1 | 2 |", "| val | 1 | 0 | 1 |", "Left out: 1 low quality, 1 failed",
                   "1 failed", "fscore_h: median", "tetrapipe consolidate"):
        assert needle in card, needle
    r = cli.invoke(app, ["export", str(dataset), str(tmp_path / "td"), "--no-progress"])
    card = (tmp_path / "td" / "README.md").read_text()
    for needle in (SHAPENET_TERMS_URL, grid_hash, "| test | 0 | 1 | 1 |", "mesh_data/sample.pth",
                   "tetrapipe export"):
        assert needle in card, needle
    # a second export into the same folder is allowed (the card is part of an export)
    assert cli.invoke(app, ["export", str(dataset), str(tmp_path / "td"),
                            "--no-progress"]).exit_code == 0


def test_card_of_non_shapenet_data_says_its_licence_is_unknown(tmp_path):
    out = make_dataset(tmp_path / "out", [("pymeshlab", "bunny", "train", 0.99)])
    ds.consolidate(out)
    card = (out / "consolidated" / "README.md").read_text()
    assert SHAPENET_TERMS_URL not in card and "their own licences apply" in card
    assert "pymeshlab (not a ShapeNet synset)" in card


def test_build_command_from_build_json():
    cmd = build_command({"source": "/s", "out": "/o", "preset": "fast",
                         "overrides": {"resolution": 64}, "synsets": ["chair", "car"],
                         "limit": 10, "grid": {"origin": "/g/128_tets.npz"},
                         "quality": {"minimum": {"fscore_h": 0.95}, "maximum": {}}})
    assert cmd == ("tetrapipe build /s /o --preset fast --resolution 64 --synsets chair,car "
                   "--limit 10 --grid /g/128_tets.npz --quality 'fscore_h>=0.95'")
    imp = build_command({"preset": "import-td", "source": "/td", "out": "/o",
                         "grid": {"origin": "/g.npz"}, "imported": {"meshes": "/m"}})
    assert imp == "tetrapipe import /td /o --format td --grid /g.npz --meshes /m"


def test_td_file_slightly_off_its_lattice_still_maps(tmp_path):
    """TD's R=128 file (spacing 0.007812) lies up to 0.012 cells off the 1/128 lattice: such a
    file maps one to one; one further off, or with two vertices on one point, is refused."""
    from tetrapipe.pipeline.quartet import quartet_cube

    grid = make_grid(R, boundary="quartet")
    v, _ = quartet_cube(R)
    squeeze = v * (1 - 0.012 / R)                 # the far faces 0.012 cells in, as at R=128
    perm = td.lattice_permutation(grid.vertices, R, squeeze)
    np.testing.assert_array_equal(perm, td.lattice_permutation(grid.vertices, R, v))
    with pytest.raises(td.TDError, match="not on the R=16 lattice"):
        td.lattice_permutation(grid.vertices, R, v * (1 - 0.2 / R))
    dup = v.copy()
    dup[1] = dup[0]
    with pytest.raises(td.TDError, match="not the dataset grid's"):
        td.lattice_permutation(grid.vertices, R, dup)
