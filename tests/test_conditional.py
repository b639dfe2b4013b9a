"""Conditional TetUNets (tetrapipe.diffusion.condition), the weight-free image embedding
(tetrapipe.diffusion.embedding) and `tetrapipe train --condition` / `sample --label / --image /
--cfg-scale`: an unconditional config builds the network it built before (pinned), a dropped
condition is the unconditional path, classifier-free guidance at scale 1 is the conditional
prediction, the label is used, the PCA embedding round-trips, and the CLI end to end."""
from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from tetrapipe.diffusion import condition as cd
from tetrapipe.diffusion import embedding as emb
from tetrapipe.diffusion import train as tr
from tetrapipe.diffusion.config import ModelConfig
from tetrapipe.diffusion.hierarchy import build_hierarchy
from tetrapipe.diffusion.unet import TetUNet
from tetrapipe.flows.cli import app
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline import store
from tetrapipe.pipeline.grid import make_grid

SMALL = dict(resolutions=[12, 8], channels=[16, 32], num_blocks=[1, 2],
             linear_attention=[True, False], attention=[False, True], dropout=[0.0, 0.0],
             knn=[8], checkpoint=[False, True], vit_depth=1)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("hier")


def _net(cfg: ModelConfig, cache, seed=0) -> TetUNet:
    h = build_hierarchy(cfg.resolutions, cache_dir=cache, knn=cfg.knn)
    torch.manual_seed(seed)
    return TetUNet(cfg, h).eval()


def _inputs(net, b=2):
    g = torch.Generator().manual_seed(1)
    return torch.randn(b, net.num_vertices[0], 7, generator=g), torch.tensor([0.5, -2.0][:b])


# ---------------------------------------------------------------------------- the model
@pytest.mark.parametrize("name, cfg, params, keys, digest, total, absolute", [
    ("toy16", ModelConfig.toy().at_resolution(16), 1020935, 96, "e9602be17be79832",
     -192.65585631504655, 3042.093069289811),
    ("small", ModelConfig(**SMALL), 326071, 122, "c2ab4ab807dffaf7",
     305.46149605792016, 1597.9904010249302)])
def test_unconditional_config_builds_the_network_of_before(cache, name, cfg, params, keys,
                                                           digest, total, absolute):
    """Parameter count, state-dict keys and shapes, and the output of seeded weights on a
    seeded input: the values of the code before conditioning existed (commit 7a3f8c1)."""
    net = _net(cfg, cache)
    sd = net.state_dict()
    got = hashlib.sha256("\n".join(f"{k}:{tuple(v.shape)}" for k, v in sd.items())
                         .encode()).hexdigest()[:16]
    assert (net.num_parameters(), len(sd), got) == (params, keys, digest)
    assert not any("condition" in k or "cross" in k for k in sd)
    x, l = _inputs(net)
    with torch.no_grad():
        y = net(x, l).double()
    assert float(y.sum()) == pytest.approx(total, rel=1e-5)
    assert float(y.abs().sum()) == pytest.approx(absolute, rel=1e-5)
    with pytest.raises(ValueError, match="unconditional"):
        net(x, l, cond=torch.tensor([0, 1]))


def _conditional(cache, kind="label", mode="film+cross_attention"):
    extra = dict(condition="label", num_labels=3) if kind == "label" else \
        dict(condition="embedding", embedding_dim=5)
    return _net(ModelConfig(**SMALL, condition_mode=mode, **extra), cache)


def _cond(kind, b=2):
    if kind == "label":
        return torch.tensor([2, 0][:b])
    return torch.randn(b, 5, generator=torch.Generator().manual_seed(4))


@pytest.mark.parametrize("kind", ["label", "embedding"])
def test_dropped_condition_is_the_unconditional_path(cache, kind):
    net = _conditional(cache, kind)
    x, l = _inputs(net)
    c = _cond(kind)
    with torch.no_grad():
        uncond = net(x, l)                                         # cond None: null condition
        dropped = net(x, l, cond=c, drop=torch.tensor([True, True]))
        mixed = net(x, l, cond=c, drop=torch.tensor([False, True]))
        full = net(x, l, cond=c)
    torch.testing.assert_close(dropped, uncond, rtol=0, atol=1e-6)
    torch.testing.assert_close(mixed[1], uncond[1], rtol=0, atol=1e-6)
    torch.testing.assert_close(mixed[0], full[0], rtol=0, atol=1e-6)
    assert (full - uncond).abs().max() > 1e-3               # the condition is not ignored


@pytest.mark.parametrize("mode", ["film", "cross_attention", "film+cross_attention"])
def test_label_changes_the_output_through_each_mode(cache, mode):
    net = _conditional(cache, "label", mode)
    x, l = _inputs(net)
    with torch.no_grad():
        a = net(x, l, cond=torch.tensor([0, 0]))
        b = net(x, l, cond=torch.tensor([1, 1]))
    assert (a - b).abs().max() > 1e-3
    names = {k.split(".")[0] for k, _ in net.named_parameters()}
    assert "condition" in names
    has_cross = any(".cross." in k for k, _ in net.named_parameters())
    assert has_cross == ("cross" in mode)
    with pytest.raises(ValueError, match="labels must be in"):
        net(x, l, cond=torch.tensor([0, 3]))


@pytest.mark.parametrize("kind", ["label", "embedding"])
def test_cfg_scale_one_is_the_conditional_prediction(cache, kind):
    net = _conditional(cache, kind)
    x, l = _inputs(net)
    c = _cond(kind)
    with torch.no_grad():
        cond, uncond = net(x, l, cond=c), net(x, l)
        torch.testing.assert_close(cd.Guided(net, c, 1.0)(x, l), cond, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(cd.Guided(net, c, 0.0)(x, l), uncond, rtol=0, atol=0)
        torch.testing.assert_close(cd.Guided(net, c, 3.0)(x, l), uncond + 3 * (cond - uncond),
                                   rtol=1e-4, atol=1e-4)
        # one condition (1, ...) for the whole batch
        one = c[:1]
        torch.testing.assert_close(cd.Guided(net, one, 2.0)(x, l)[1],
                                   cd.Guided(net, one.expand(2, *one.shape[1:]), 2.0)(x, l)[1],
                                   rtol=1e-5, atol=1e-5)
    assert isinstance(cd.sampler_model(net, c, 1.0), cd.Conditioned)
    assert isinstance(cd.sampler_model(net, c, 2.0), cd.Guided)


def test_gradients_reach_the_condition_through_checkpointed_blocks(cache):
    """Gradient checkpointing passes the context tokens on: the same gradients as without
    it, and they reach the label table and every cross-attention."""
    grads = []
    for ck in (False, True):
        cfg = ModelConfig(**{**SMALL, "checkpoint": [ck, ck]}, condition="label", num_labels=3,
                          condition_mode="film+cross_attention")
        net = _net(cfg, cache).train()
        x, l = _inputs(net)
        net(x, l, cond=torch.tensor([1, 2])).square().mean().backward()
        grads.append({k: p.grad.clone() for k, p in net.named_parameters()})
    for k in grads[0]:
        torch.testing.assert_close(grads[0][k], grads[1][k], rtol=1e-4, atol=1e-6)
    assert grads[1]["condition.table.weight"][1:3].abs().sum() > 0
    assert grads[1]["condition.table.weight"][0].abs().sum() == 0      # label 0 unused
    cross = [k for k in grads[1] if ".cross.kv." in k]
    assert cross and all(grads[1][k].abs().sum() > 0 for k in cross)


def test_cross_attention_reads_no_other_vertex(cache):
    """The conditional network's reach is the unconditional one's (pruning is unchanged)."""
    plain = _net(ModelConfig(**SMALL), cache)
    net = _conditional(cache, "label", "cross_attention")
    needed = np.zeros(plain.num_vertices[0], bool)
    needed[::17] = True
    for a, b in zip(plain.reach(needed), net.reach(needed)):
        np.testing.assert_array_equal(a, b)


def test_condition_dropout_is_a_pure_function_of_the_step():
    values = np.arange(50) % 3
    b = cd.CondBatches(values, dropout=0.3, seed=2)
    c1, d1 = b.batch(np.arange(50), 7, "cpu")
    c2, d2 = b.batch(np.arange(50), 7, "cpu")
    assert torch.equal(c1, c2) and torch.equal(d1, d2) and torch.equal(c1, torch.as_tensor(values))
    assert 5 < int(d1.sum()) < 30
    assert not torch.equal(d1, b.batch(np.arange(50), 8, "cpu")[1])
    assert int(cd.CondBatches(values, 0.0, 2).batch(np.arange(50), 7, "cpu")[1].sum()) == 0


# ---------------------------------------------------------------------------- data and runs
R = 16


def write_two_classes(out, per_class=2, resolution=R):
    """Spheres (synset "small", radii 0.3..) and boxes (synset "big", half-sides 0.55..) with
    flat colours, on the R grid, plus a manifest (all in split train)."""
    grid = make_grid(resolution)
    v = grid.vertices.astype(np.float64)
    for s, name in enumerate(("small", "big")):
        for k in range(per_class):
            if s == 0:
                sdf = np.linalg.norm(v, axis=1) - (0.3 + 0.08 * k)
            else:
                sdf = np.abs(v).max(axis=1) - (0.55 + 0.08 * k)
            color = np.tile([[0.9, 0.2, 0.1]] if s == 0 else [[0.1, 0.3, 0.9]], (len(v), 1))
            key = f"{name}-{k}"
            meta = {"key": key, "metrics": {"chamfer_l1": 0.01, "fscore_h": 0.99},
                    "grid": {"resolution": resolution, "hash": grid.hash},
                    "config": {"deform_bound2": 2.0}}
            store.write_record(mf.record_folder(out, name, f"m{k}"),
                               sdf=np.where(sdf < 0, -1.0, 1.0).astype(np.float32),
                               deform=np.zeros((len(v), 3), np.float32),
                               color=color.astype(np.float32), meta=meta)
            mf.Manifest(out).append({"synset": name, "model_id": f"m{k}", "status": "done",
                                     "record_key": key, "split": "train"})
    return out


@pytest.fixture(scope="module")
def two_classes(tmp_path_factory):
    from tetrapipe.pipeline.dataset import consolidate

    out = write_two_classes(tmp_path_factory.mktemp("cond") / "out")
    consolidate(out)
    return out


def test_pca_embedding_round_trips_through_a_picture(two_classes, tmp_path):
    """Fit on the training renders; a training render written as a PNG and read back as
    `sample --image` reads it embeds next to its stored vector, farther from the others."""
    from tetrapipe.flows.train import dataset_renders, image_condition
    from tetrapipe.pipeline.dataset import TetDataset

    ds = TetDataset(two_classes, "train")
    cond = image_condition(ds, tmp_path / "run")
    assert (tmp_path / "run" / emb.PCA_NAME).is_file()
    keys = list(ds.keys)
    vecs = np.stack([cond.embeddings[k] for k in keys])          # (S, V, E)
    assert vecs.shape == (4, len(emb.VIEWS), emb.PCA_DIM) and np.isfinite(vecs).all()
    renders = dataset_renders(ds, {keys[0]})[keys[0]]
    color, mask = renders[0]
    rgba = np.concatenate([color, mask[..., None]], -1)
    Image.fromarray((rgba * 255).round().astype(np.uint8), "RGBA").save(tmp_path / "v.png")
    state = cond.state()
    e = emb.embed_picture(state, tmp_path / "run", tmp_path / "v.png")
    d = np.linalg.norm(vecs[:, 0] - e, axis=1)
    assert d[0] < 0.05 * np.linalg.norm(vecs[0, 0]) + 1e-3, d
    assert d[0] < 0.2 * d[1:].min(), d
    # a second call reuses the stored PCA and the cache (same vectors, no refit)
    again = image_condition(ds, tmp_path / "run")
    np.testing.assert_array_equal(again.embeddings[keys[1]], cond.embeddings[keys[1]])


def test_a_conditional_run_resumes_bit_for_bit(two_classes, tmp_path):
    """Conditions and their dropout are a pure function of (seed, step): 2 + 2 steps are
    the 4-step run; the checkpoint keeps the labels, and another label set is refused."""
    from test_train import cfg

    mcfg = ModelConfig(**{**ModelConfig.toy().at_resolution(R).to_dict(), "condition": "label",
                          "num_labels": 2, "condition_mode": "film+cross_attention"})
    cond = cd.RunCondition("label", labels=["big", "small"])
    c = dict(batch_size=2, checkpoint_every=2, cond_dropout=0.5)
    tr.train(two_classes, tmp_path / "whole", cfg(steps=4, **c), mcfg, condition=cond)
    tr.train(two_classes, tmp_path / "split", cfg(steps=2, **c), mcfg, condition=cond)
    tr.train(two_classes, tmp_path / "split", cfg(steps=4, **c), mcfg, condition=cond)
    a = tr.load_checkpoint(tmp_path / "whole" / tr.CHECKPOINT_NAME)
    b = tr.load_checkpoint(tmp_path / "split" / tr.CHECKPOINT_NAME)
    assert a["condition"] == b["condition"] == {"kind": "label", "labels": ["big", "small"]}
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    with pytest.raises(ValueError, match="another condition"):
        tr.train(two_classes, tmp_path / "split", cfg(steps=5, **c), mcfg,
                 condition=cd.RunCondition("label", labels=["small", "big"]))
    with pytest.raises(ValueError, match="needs a condition"):
        tr.train(two_classes, tmp_path / "new", cfg(steps=1), mcfg)


CALLS = []


def colour_encoder(image):
    """A user encoder for the tests: mean colour inside the alpha mask, and the mask's area."""
    CALLS.append(image.shape)
    a = image[..., 3]
    return np.r_[(image[..., :3] * a[..., None]).sum((0, 1)) / max(a.sum(), 1e-9), a.mean()]


def test_encoder_embeddings_are_cached_per_record(two_classes, tmp_path):
    from tetrapipe.flows.train import image_condition
    from tetrapipe.pipeline.dataset import TetDataset

    ds = TetDataset(two_classes, "train")
    CALLS.clear()
    cond = image_condition(ds, tmp_path / "run", encoder="test_conditional:colour_encoder")
    assert len(CALLS) == len(ds) * len(emb.VIEWS) and CALLS[0] == (emb.IMAGE_SIZE,) * 2 + (4,)
    assert (tmp_path / "run" / emb.CACHE_NAME).is_file()
    assert not (tmp_path / "run" / emb.PCA_NAME).exists()
    red = cond.embeddings["small/m0"][0]          # the spheres are red, the boxes blue
    blue = cond.embeddings["big/m0"][0]
    assert red[0] > 0.8 and red[2] < 0.2 and blue[2] > 0.8 and blue[0] < 0.2
    assert cond.embeddings["big/m0"][0, 3] > cond.embeddings["small/m0"][0, 3]   # bigger
    CALLS.clear()
    again = image_condition(ds, tmp_path / "run", encoder="test_conditional:colour_encoder")
    assert CALLS == []                            # every record from the cache
    np.testing.assert_array_equal(again.embeddings["big/m1"], cond.embeddings["big/m1"])
    # a picture is embedded by the same encoder at sampling
    Image.new("RGB", (20, 20), (0, 0, 255)).save(tmp_path / "blue.png")
    e = emb.embed_picture(cond.state(), tmp_path / "run", tmp_path / "blue.png")
    np.testing.assert_allclose(e[:3], [0, 0, 1], atol=1e-6)
    with pytest.raises(ValueError, match="cannot be imported"):
        image_condition(ds, tmp_path / "r2", encoder="no_such_module:f")


def _ok(res):
    assert res.exit_code == 0, res.output
    return res


def test_cli_label_condition_end_to_end(two_classes, tmp_path, prefect_harness):
    run = tmp_path / "run"
    r = CliRunner()
    _ok(r.invoke(app, ["train", str(two_classes), str(run), "--condition", "label",
                       "--steps", "3", "--batch", "2"]))
    ck = tr.load_checkpoint(run / tr.CHECKPOINT_NAME)
    assert ck["condition"] == {"kind": "label", "labels": ["big", "small"]}
    assert ck["model_config"]["condition"] == "label" and ck["model_config"]["num_labels"] == 2
    res = _ok(r.invoke(app, ["sample", str(run), str(tmp_path / "s"), "--label", "small",
                             "--cfg-scale", "2", "--count", "1", "--steps", "3", "--json"]))
    doc = json.loads(res.stdout)
    assert doc["condition"] == {"label": "small", "image": None, "cfg_scale": 2.0}
    assert (tmp_path / "s" / "sample_000.ply").is_file()
    assert (tmp_path / "s" / "sample_000.npz").is_file()
    for args, why in ((["--label", "chair"], "not one of the run's"),
                      (["--image", str(tmp_path / "s" / "preview.png")], "use --label"),
                      (["--cfg-scale", "2"], "--cfg-scale needs")):
        res = r.invoke(app, ["sample", str(run), str(tmp_path / "x"), "--count", "1", *args])
        assert res.exit_code == 2 and why in res.output, (args, res.output)
    res = r.invoke(app, ["train", str(two_classes), str(tmp_path / "r2"), "--condition", "colour"])
    assert res.exit_code == 2 and "--condition must be" in res.output


def test_cli_refuses_a_label_on_an_unconditional_run(two_classes, tmp_path):
    from test_train import cfg

    tr.train(two_classes, tmp_path / "run", cfg(steps=1, batch_size=1),
             ModelConfig.toy().at_resolution(R))
    res = CliRunner().invoke(app, ["sample", str(tmp_path / "run"), str(tmp_path / "s"),
                                   "--label", "small"])
    assert res.exit_code == 2 and "unconditional run" in res.output, res.output


def test_cli_image_condition_end_to_end(two_classes, tmp_path, prefect_harness):
    run = tmp_path / "run"
    r = CliRunner()
    _ok(r.invoke(app, ["train", str(two_classes), str(run), "--condition", "image",
                       "--steps", "2", "--batch", "2"]))
    ck = tr.load_checkpoint(run / tr.CHECKPOINT_NAME)
    assert ck["condition"]["kind"] == "image" and ck["condition"]["pca"] == emb.PCA_NAME
    assert ck["model_config"]["embedding_dim"] == emb.PCA_DIM
    img = Image.new("RGB", (40, 40), (255, 255, 255))
    img.paste((200, 40, 20), (10, 10, 30, 30))
    img.save(tmp_path / "red.png")
    res = _ok(r.invoke(app, ["sample", str(run), str(tmp_path / "s"), "--image",
                             str(tmp_path / "red.png"), "--count", "1", "--steps", "2"]))
    assert (tmp_path / "s" / "sample_000.ply").is_file()
    (tmp_path / "bad.png").write_bytes(b"not a png")
    for args, why in ((["--image", str(tmp_path / "bad.png")], "not a readable picture"),
                      (["--image", str(tmp_path / "none.png")], "not found"),
                      (["--label", "small"], "use --image")):
        res = r.invoke(app, ["sample", str(run), str(tmp_path / "x"), "--count", "1", *args])
        assert res.exit_code == 2 and why in res.output, (args, res.output)
