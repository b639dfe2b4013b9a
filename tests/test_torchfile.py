"""pipeline.torchfile: a torch.save file's structure read without torch, against torch.load."""
import io
import os
import pickle
import subprocess
import sys
import zipfile

import pytest
import torch

from tetrapipe.pipeline import torchfile as tf


def _saved(obj, path):
    torch.save(obj, path)
    return path


def test_peek_matches_torch_load(tmp_path):
    base = torch.arange(24, dtype=torch.float32).reshape(4, 6)
    state = {"step": 7, "model": {"w": base, "view": base[1:, ::2], "t": base.t(),
                                  "h": torch.zeros(3, dtype=torch.float16),
                                  "bf": torch.ones(2, 2, dtype=torch.bfloat16),
                                  "i": torch.arange(5), "b": torch.tensor([True]),
                                  "scalar": torch.tensor(2.5, dtype=torch.float64)},
             "cfg": {"channels": [16, 32], "pair": (1, 2), "none": None, "lr": 1e-4,
                     "name": "toy"},
             "rng": {"torch": torch.get_rng_state()}}
    path = _saved(state, tmp_path / "ck.pt")
    got, ref = tf.peek(path), torch.load(path, weights_only=True)
    assert got["step"] == 7 and got["cfg"] == ref["cfg"]
    listed = dict(tf.tensors(got))
    for name, t in [("model." + k, v) for k, v in ref["model"].items()] + \
            [("rng.torch", ref["rng"]["torch"])]:
        info = listed.pop(name)
        assert info.shape == tuple(t.shape), name
        assert info.dtype == str(t.dtype).removeprefix("torch."), name
        assert info.nbytes == t.numel() * t.element_size(), name
    assert not listed


def test_peek_refuses_code_and_bad_storages(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    evil = tmp_path / "evil.pt"
    torch.save({"x": Evil()}, evil)
    with pytest.raises(tf.TorchFileError, match=r"evil.pt: refused pickle .*posix.system|"
                                                r"evil.pt: refused pickle .*os.system"):
        tf.peek(evil)
    # a storage record cut short: the pickle declares more items than the record holds
    good = _saved({"w": torch.zeros(100)}, tmp_path / "good.pt")
    short = tmp_path / "short.pt"
    with zipfile.ZipFile(good) as zi, zipfile.ZipFile(short, "w") as zo:
        for i in zi.infolist():
            data = zi.read(i)
            zo.writestr(i.filename, data[:40] if i.filename.endswith("/data/0") else data)
    with pytest.raises(tf.TorchFileError, match=r"storage 0 declares 100 x 4 bytes, its record "
                                                r"holds 40"):
        tf.peek(short)
    (tmp_path / "plain.pt").write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(tf.TorchFileError, match="plain.pt: not a readable torch zip"):
        tf.peek(tmp_path / "plain.pt")


def _bomb(path, declared: int):
    """A torch zip whose storage record is `declared` zero bytes, deflated (a few MB on disk
    for a GB): the sample.pth bomb of issue 27, item 2."""
    buf = io.BytesIO()
    torch.save({"sdf": torch.zeros(1)}, buf)
    with zipfile.ZipFile(io.BytesIO(buf.getvalue())) as zi, \
            zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zo:
        for i in zi.infolist():
            if i.filename.endswith("/data/0"):
                info = zipfile.ZipInfo(i.filename)
                info.compress_type = zipfile.ZIP_DEFLATED
                with zo.open(info, "w", force_zip64=True) as fh:
                    chunk = bytes(1 << 22)
                    for _ in range(declared // len(chunk)):
                        fh.write(chunk)
            else:
                zo.writestr(i.filename, zi.read(i))
    return path


def test_bomb_refused_from_the_directory_without_torch(tmp_path):
    bomb = _bomb(tmp_path / "sample.pth", 1 << 30)
    assert os.path.getsize(bomb) < 8 << 20
    with pytest.raises(tf.TorchFileError, match=r"sample.pth: declares 10737\d+ bytes uncompressed, more than 67108864 a sample"):
        tf.check_declared(bomb, 64 << 20, "a sample")
    with pytest.raises(tf.TorchFileError, match=r"zip records declare 10737\d+ bytes"):
        tf.peek(bomb, max_bytes=64 << 20)
    # the module never imports torch: a fresh interpreter refuses the bomb with torch absent
    code = ("import sys; from tetrapipe.pipeline import torchfile as tf\n"
            "try:\n    tf.peek(sys.argv[1], max_bytes=1 << 26)\n"
            "except tf.TorchFileError as e:\n    print('refused', e)\n"
            "assert 'torch' not in sys.modules, 'torch was imported'\n")
    res = subprocess.run([sys.executable, "-c", code, str(bomb)], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("refused") and "1073742" in res.stdout
