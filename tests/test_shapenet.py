"""ShapeNet / plain-folder discovery, split CSV filtering, synset table."""
from __future__ import annotations

import csv
from pathlib import Path

import pytest

from tetrapipe.pipeline.errors import ShapeError
from tetrapipe.pipeline.ingest import load_record
from tetrapipe.pipeline.shapenet import SYNSETS, ShapeRecord, discover, safe_id, synset_id

TRI = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n"


def put(path: Path, text: str = TRI) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


@pytest.fixture
def v2(tmp_path):
    root = tmp_path / "ShapeNetCore.v2"
    for syn, model in [("02691156", "b1"), ("02691156", "a2"), ("03001627", "c3"),
                       ("03790512", "m4"), ("09999999", "u5")]:
        put(root / syn / model / "models" / "model_normalized.obj")
        put(root / syn / model / "models" / "model_normalized.mtl", "newmtl x\n")
    (root / "03001627" / "nomesh" / "images").mkdir(parents=True)  # model without its OBJ
    put(root / "taxonomy.json", "[]")
    put(root / "02691156" / ".hidden" / "models" / "model_normalized.obj")
    return root


def write_split(path: Path, rows) -> Path:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "synsetId", "subSynsetId", "modelId", "split"])
        for i, (syn, model, split) in enumerate(rows):
            w.writerow([i, syn, syn, model, split])
    return path


def test_synset_table():
    assert len(SYNSETS) == 55
    assert all(len(k) == 8 and k.isdigit() for k in SYNSETS)
    assert len(set(SYNSETS.values())) == 55
    for k, name in {"02691156": "airplane", "02958343": "car", "03001627": "chair",
                    "03790512": "motorbike", "04379243": "table", "04530566": "watercraft"}.items():
        assert SYNSETS[k] == name
    assert synset_id("Chair") == synset_id("03001627") == "03001627"
    assert synset_id("motorcycle") == "03790512" and synset_id("trash_bin") == "02747177"
    assert synset_id("2691156") == "02691156"  # spreadsheet-mangled id
    assert synset_id("spaceship") is None


def test_v2_tree(v2):
    recs = discover(v2)
    assert [r.key for r in recs] == ["02691156/a2", "02691156/b1", "03001627/c3",
                                     "03001627/nomesh", "03790512/m4", "09999999/u5"]
    by = {r.key: r for r in recs}
    assert by["02691156/a2"].path == v2 / "02691156" / "a2" / "models" / "model_normalized.obj"
    assert by["03790512/m4"].synset_name == "motorbike"
    assert by["09999999/u5"].synset_name == "09999999"  # unknown id: the folder name
    assert all(r.root == v2 and r.split is None for r in recs)
    assert len(load_record(by["02691156/a2"]).faces) == 4


def test_model_without_mesh_fails_missing_mesh(v2):
    rec = {r.key: r for r in discover(v2)}["03001627/nomesh"]
    assert rec.path is None
    with pytest.raises(ShapeError) as info:
        load_record(rec)
    assert info.value.reason == "missing_mesh"
    assert info.value.path == str(v2 / "03001627" / "nomesh")


def test_v1_tree_and_synset_folder_as_root(tmp_path):
    root = tmp_path / "v1"
    put(root / "02958343" / "car1" / "model.obj")
    put(root / "02958343" / "car2" / "model.obj")
    put(root / "02958343" / "car2" / "model.mtl", "newmtl a\n")
    recs = discover(root)
    assert [(r.synset, r.synset_name, r.model_id) for r in recs] == [
        ("02958343", "car", "car1"), ("02958343", "car", "car2")]
    assert recs[0].path.name == "model.obj"
    assert [r.key for r in discover(root / "02958343")] == ["02958343/car1", "02958343/car2"]
    assert [r.key for r in discover(root / "02958343" / "car1")] == ["02958343/car1"]


def test_plain_folder(tmp_path):
    root = tmp_path / "meshes"
    put(root / "b.obj")
    put(root / "A.obj")
    put(root / "my chair (1).obj")
    put(root / "sub" / "x.obj")
    put(root / "sub" / "x.stl", "solid x\nendsolid x\n")
    put(root / "sub" / "deeper" / "y.ply", "ply\n")
    put(root / "sub" / "x_" / "z.off", "OFF\n")
    put(root / "notes.txt", "hello")
    put(root / "tex.png", "png")
    put(root / ".git" / "hidden.obj")
    recs = discover(root)
    keys = [r.key for r in recs]
    # sorted by (synset, model_id); same stems in one folder get the extension appended
    assert keys == ["A", "b", "my_chair_1", "sub/x", "sub/x-stl", "sub/deeper/y", "sub/x_/z"]
    by = {r.key: r for r in recs}
    assert by["sub/x-stl"].path.suffix == ".stl" and by["sub/x"].path.suffix == ".obj"
    assert by["sub/deeper/y"].synset == "sub/deeper" and by["sub/deeper/y"].synset_name == "deeper"
    assert by["A"].synset == "" and by["A"].synset_name == ""


def test_safe_id():
    assert safe_id("my chair (1)") == "my_chair_1"
    assert safe_id("../..") == "model" and safe_id(".hidden.") == "hidden"
    assert safe_id("ok-name_1.v2") == "ok-name_1.v2"
    assert safe_id("stuhl_ü") == "stuhl"


def test_split_csv_filtering(v2, tmp_path):
    csv_path = write_split(tmp_path / "all.csv", [
        ("02691156", "a2", "train"), ("2691156", "b1", "test"),  # leading zero lost
        ("03001627", "c3", "val"), ("03790512", "m4", "train")])
    labelled = {r.key: r.split for r in discover(v2, split_csv=csv_path)}
    assert labelled["02691156/b1"] == "test" and labelled["09999999/u5"] is None
    train = discover(v2, split_csv=csv_path, split="train")
    assert [r.key for r in train] == ["02691156/a2", "03790512/m4"]
    assert all(r.split == "train" for r in train)
    assert [r.key for r in discover(v2, split_csv=csv_path, split="val")] == ["03001627/c3"]
    with pytest.raises(ValueError):
        discover(v2, split="train")
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="modelId|synsetId"):
        discover(v2, split_csv=bad)


def test_synsets_by_name_and_id_and_limit(v2, tmp_path):
    assert [r.key for r in discover(v2, synsets=["airplane"])] == ["02691156/a2", "02691156/b1"]
    assert [r.key for r in discover(v2, synsets="03001627")] == ["03001627/c3", "03001627/nomesh"]
    assert [r.key for r in discover(v2, synsets=["motorcycle", "chair"])] == [
        "03001627/c3", "03001627/nomesh", "03790512/m4"]
    assert [r.key for r in discover(v2, synsets=["09999999"])] == ["09999999/u5"]
    assert discover(v2, synsets=["spaceship"]) == []
    # limit applies after filtering and after sorting
    assert [r.key for r in discover(v2, synsets=["chair", "airplane"], limit=3)] == [
        "02691156/a2", "02691156/b1", "03001627/c3"]
    csv_path = write_split(tmp_path / "s.csv", [("03001627", "c3", "train"),
                                                ("02691156", "b1", "train")])
    assert [r.key for r in discover(v2, split_csv=csv_path, split="train", limit=1)] == [
        "02691156/b1"]
    # plain folders filter on folder names
    put(tmp_path / "plain" / "chairs" / "a.obj")
    put(tmp_path / "plain" / "tables" / "b.obj")
    assert [r.key for r in discover(tmp_path / "plain", synsets=["tables"])] == ["tables/b"]


def test_ordering_is_deterministic(tmp_path):
    root = tmp_path / "r"
    for name in ["zeta", "alpha", "Mid", "beta"]:
        put(root / "03001627" / name / "models" / "model_normalized.obj")
        put(root / "02691156" / name / "model.obj")
    recs = discover(root)
    assert [(r.synset, r.model_id) for r in recs] == sorted((r.synset, r.model_id) for r in recs)
    assert recs == discover(root)


def test_record_round_trip_and_key(v2):
    for r in discover(v2):
        assert ShapeRecord.from_dict(r.to_dict()) == r
        assert r.key == f"{r.synset}/{r.model_id}"


def test_symlink_loop_terminates(tmp_path):
    root = tmp_path / "loop"
    put(root / "a" / "m.obj")
    (root / "a" / "back").symlink_to(root, target_is_directory=True)
    keys = [r.key for r in discover(root)]
    assert keys.count("a/m") == 1 and len(keys) <= 2


def test_not_a_folder(tmp_path):
    with pytest.raises(ValueError):
        discover(tmp_path / "missing")


def test_clean_v2_fast_path_agrees_with_the_general_checks(tmp_path, monkeypatch):
    """Model folders reached without a symlink and holding a real models/ folder with a
    regular mesh skip the escape checks (two lstat calls); every other layout goes the general
    way. Discovery gives the same records with the fast path switched off."""
    import os

    from tetrapipe.pipeline import shapenet as sn

    root = tmp_path / "src"
    syn = root / "02691156"
    put(syn / "plain" / "models" / "model_normalized.obj")
    put(tmp_path / "away" / "models" / "model_normalized.obj")
    (syn / "linked_models").mkdir(parents=True)
    (syn / "linked_models" / "models").symlink_to(tmp_path / "away" / "models",
                                                  target_is_directory=True)
    put(syn / "inside_link" / "models" / "real.obj")
    (syn / "inside_link" / "models" / "model_normalized.obj").symlink_to("real.obj")
    put(tmp_path / "secret.obj")
    (syn / "outside_link" / "models").mkdir(parents=True)
    (syn / "outside_link" / "models" / "model_normalized.obj").symlink_to(tmp_path / "secret.obj")
    (syn / "fifo" / "models").mkdir(parents=True)
    os.mkfifo(syn / "fifo" / "models" / "model_normalized.obj")
    put(syn / "v1" / "model.obj")
    (syn / "dir_mesh" / "models" / "model_normalized.obj").mkdir(parents=True)
    fast = {r.key: r for r in discover(root)}
    monkeypatch.setattr(sn, "_clean_v2_mesh", lambda folder: None)
    slow = {r.key: r for r in discover(root)}
    assert fast == slow
    assert fast["02691156/plain"].problem is None and fast["02691156/plain"].path.is_file()
    assert fast["02691156/linked_models"].problem == "outside_source"
    assert fast["02691156/outside_link"].problem == "outside_source"
    assert fast["02691156/inside_link"].problem is None
    assert fast["02691156/fifo"].problem == "not_a_file"
    assert fast["02691156/v1"].path.name == "model.obj"



def test_discovery_of_a_relative_root_gives_normalised_paths(tmp_path, monkeypatch):
    """The fast path keeps mesh and folder paths as strs until read: they must equal
    str(Path(...)) (scandir's paths under "." start with "./"), the same as the general path
    gives, and the same records either way; mesh_text reads them without making a Path."""
    from tetrapipe.pipeline import shapenet as sn

    put(tmp_path / "02691156" / "a" / "models" / "model_normalized.obj")
    put(tmp_path / "02691156" / "b" / "models" / "model_normalized.obj")
    put(tmp_path / "plain" / "models" / "model_normalized.obj")     # a model outside a synset
    put(tmp_path / "lone.obj")
    monkeypatch.chdir(tmp_path)
    fast = discover(".", split_csv=None)
    texts = [r.mesh_text for r in fast]          # before any .path read
    assert "02691156/a/models/model_normalized.obj" in texts
    assert texts == [str(r.path) for r in fast] and all(not t.startswith("./") for t in texts)
    folders = {r.key: str(r.folder) for r in fast if r.folder is not None}
    assert folders["02691156/a"] == "02691156/a" and folders["plain"] == "plain"
    monkeypatch.setattr(sn, "_clean_v2_mesh", lambda folder: None)
    assert fast == discover(".")
    assert all(isinstance(r.path, Path) for r in fast)