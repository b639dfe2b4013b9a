"""A torch.save file read without torch: its zip directory and its pickle's structure.

`torch.load` costs a torch import (~1.7 s, ~290 MB on the 2-core VM) before a file can be
refused; commands that must refuse a hostile file within 2 s and 300 MB (issue 27: a deflate
bomb `sample.pth`, a checkpoint whose config asks for a 10 GB grid) look at it with this module
first. `peek` runs the pickle with a restricted unpickler that knows only what a weights-only
state holds (tensors, OrderedDict, containers, numbers, strings) and returns the structure
with each tensor replaced by a `TensorInfo` (dtype, shape, bytes): no storage is read, so the
cost is that of the pickle record (bounded) whatever the tensors declare. The real load
(`torch.load(weights_only=True)`) still follows; this is an early, cheap refusal, not a loader.
"""
from __future__ import annotations

import collections
import io
import math
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path

#: torch's legacy typed-storage names (what torch.save writes) -> (dtype name, bytes per item)
STORAGE_DTYPES: dict[str, tuple[str, int]] = {
    "DoubleStorage": ("float64", 8), "FloatStorage": ("float32", 4),
    "HalfStorage": ("float16", 2), "BFloat16Storage": ("bfloat16", 2),
    "LongStorage": ("int64", 8), "IntStorage": ("int32", 4), "ShortStorage": ("int16", 2),
    "CharStorage": ("int8", 1), "ByteStorage": ("uint8", 1), "BoolStorage": ("bool", 1),
    "ComplexDoubleStorage": ("complex128", 16), "ComplexFloatStorage": ("complex64", 8),
    "UntypedStorage": ("uint8", 1),
}
#: The largest pickle record read: a run checkpoint's is tens of KB (its tensors are references
#: into other zip records); a pickle builds at most ~20 bytes of objects per byte of opcodes.
MAX_PICKLE_BYTES = 4 << 20
#: The most zip records a torch file may have (one per storage, plus a few).
MAX_RECORDS = 1 << 16


class TorchFileError(ValueError):
    """A torch file refused from its zip directory or pickle structure (names the file)."""


@dataclass(frozen=True)
class TensorInfo:
    """What a pickled tensor declares, without its data: dtype name, shape, the storage record
    it views (`key`) and that storage's item count."""

    dtype: str
    shape: tuple[int, ...]
    key: str
    storage_items: int
    itemsize: int

    @property
    def numel(self) -> int:
        return math.prod(self.shape)

    @property
    def nbytes(self) -> int:
        return self.numel * self.itemsize


@dataclass(frozen=True)
class _StorageType:
    name: str


def _rebuild_tensor(storage, offset, size, stride, *_rest):
    """torch._utils._rebuild_tensor_v2's stand-in: the view's extent checked against its
    storage (a view past its storage is malformed)."""
    dtype, itemsize, key, items = storage
    shape = tuple(size) if isinstance(size, (tuple, list)) else ()
    strides = tuple(stride) if isinstance(stride, (tuple, list)) else ()
    if not all(isinstance(v, int) and v >= 0 for v in (offset, *shape, *strides)) \
            or len(shape) != len(strides):
        raise pickle.UnpicklingError(f"tensor of storage {key}: bad size/stride/offset")
    if shape and min(shape) > 0:
        last = offset + sum((n - 1) * s for n, s in zip(shape, strides))
        if last >= items:
            raise pickle.UnpicklingError(f"tensor of storage {key} reaches item {last} of "
                                         f"a storage of {items}")
    return TensorInfo(dtype, shape, str(key), int(items), itemsize)


_GLOBALS = {("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
            ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
            ("collections", "OrderedDict"): collections.OrderedDict,
            ("builtins", "set"): set, ("builtins", "frozenset"): frozenset}


class _Unpickler(pickle.Unpickler):
    def __init__(self, data: bytes, record_sizes: dict[str, int]):
        super().__init__(io.BytesIO(data))
        self._sizes = record_sizes

    def find_class(self, module: str, name: str):
        if module == "torch" and name in STORAGE_DTYPES:
            return _StorageType(name)
        try:
            return _GLOBALS[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(f"global {module}.{name} is not part of a "
                                         "weights-only state") from None

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"
                and isinstance(pid[1], _StorageType) and isinstance(pid[4], int)):
            raise pickle.UnpicklingError(f"persistent id {str(pid)[:80]} is not a storage")
        dtype, itemsize = STORAGE_DTYPES[pid[1].name]
        key, items = str(pid[2]), pid[4]
        size = self._sizes.get(key)
        if size is None:
            raise pickle.UnpicklingError(f"storage {key} has no record in the file")
        if items < 0 or items * itemsize > size:
            raise pickle.UnpicklingError(f"storage {key} declares {items} x {itemsize} bytes, "
                                         f"its record holds {size}")
        return dtype, itemsize, key, items


def declared_bytes(path: str | Path) -> int:
    """Bytes the file declares uncompressed: the sum of its zip records' sizes (a torch zip),
    else its size. OSError / zipfile errors propagate."""
    path = Path(path)
    if not zipfile.is_zipfile(path):
        return path.stat().st_size
    with zipfile.ZipFile(path) as zf:
        return max(path.stat().st_size, sum(i.file_size for i in zf.infolist()))


def check_declared(path: str | Path, budget: int, what: str = "the file") -> int:
    """declared_bytes(path), refused (TorchFileError naming the file) above `budget` bytes or
    when unreadable; nothing is decompressed."""
    try:
        n = declared_bytes(path)
    except (OSError, zipfile.BadZipFile, zipfile.LargeZipFile, ValueError) as exc:
        raise TorchFileError(f"{path}: unreadable ({type(exc).__name__}: {exc})") from None
    if n > budget:
        raise TorchFileError(f"{path}: declares {n} bytes uncompressed, more than {budget} "
                             f"{what} may; refused before loading")
    return n


def peek(path: str | Path, max_bytes: int | None = None,
         max_pickle_bytes: int = MAX_PICKLE_BYTES):
    """The object a torch.save zip file holds, tensors as TensorInfo, read without torch and
    without reading any storage. max_bytes: the most bytes its records may declare
    uncompressed (None: no cap). Raises TorchFileError naming the file: not a torch zip, too
    many records, a pickle record above max_pickle_bytes, a global outside a weights-only
    state, a storage larger than its record, a tensor view past its storage."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            if len(infos) > MAX_RECORDS:
                raise TorchFileError(f"{path}: {len(infos)} zip records, more than {MAX_RECORDS}")
            total = sum(i.file_size for i in infos)
            if max_bytes is not None and total > max_bytes:
                raise TorchFileError(f"{path}: its zip records declare {total} bytes "
                                     f"uncompressed, more than {max_bytes}")
            pkl = [i for i in infos if i.filename.endswith("/data.pkl")
                   and i.filename.count("/") == 1]
            if len(pkl) != 1:
                raise TorchFileError(f"{path}: not a torch zip file (no single <root>/data.pkl)")
            root = pkl[0].filename.split("/", 1)[0]
            if pkl[0].file_size > max_pickle_bytes:
                raise TorchFileError(f"{path}: pickle record of {pkl[0].file_size} bytes, "
                                     f"more than {max_pickle_bytes}")
            with zf.open(pkl[0]) as f:
                data = f.read(max_pickle_bytes + 1)
            prefix = f"{root}/data/"
            sizes = {i.filename[len(prefix):]: i.file_size for i in infos
                     if i.filename.startswith(prefix)}
    except TorchFileError:
        raise
    except (OSError, zipfile.BadZipFile, zipfile.LargeZipFile, ValueError, EOFError) as exc:
        raise TorchFileError(f"{path}: not a readable torch zip file "
                             f"({type(exc).__name__}: {exc})") from None
    try:
        return _Unpickler(data, sizes).load()
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, KeyError, IndexError,
            AttributeError, RecursionError, MemoryError) as exc:
        raise TorchFileError(f"{path}: refused pickle ({type(exc).__name__}: "
                             f"{str(exc)[:200]})") from None


def tensors(obj, prefix: str = "") -> list[tuple[str, TensorInfo]]:
    """Every TensorInfo in a peeked structure with its path ("model.w", "rng.torch")."""
    out: list[tuple[str, TensorInfo]] = []
    stack = [(prefix, obj)]
    while stack:
        name, o = stack.pop()
        if isinstance(o, TensorInfo):
            out.append((name, o))
        elif isinstance(o, dict):
            stack.extend((f"{name}.{k}" if name else str(k), v) for k, v in o.items())
        elif isinstance(o, (list, tuple)):
            stack.extend((f"{name}[{i}]", v) for i, v in enumerate(o))
    return sorted(out, key=lambda t: t[0])
