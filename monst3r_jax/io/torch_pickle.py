"""Read PyTorch ``torch.save`` files without torch, safely.

A ``.pth`` written by torch >= 1.6 is a zip archive::

    <prefix>/data.pkl        pickle of the saved object; tensors refer to storages by key
    <prefix>/data/<key>      raw bytes of each storage (little-endian unless <prefix>/byteorder says otherwise)
    <prefix>/byteorder       'little' | 'big' (absent in files from torch < 1.10: little)

The pickle is read by a restricted unpickler: ``find_class`` resolves only the few globals such a checkpoint
needs (tensor/storage rebuilders, ``OrderedDict``, ``argparse.Namespace`` replaced by an inert stand-in,
numpy scalars) and refuses every other global *before* anything is called, so a crafted file cannot run
code. Tensors come back as numpy arrays (bfloat16 as ``ml_dtypes.bfloat16``), containers as plain
Python containers.
"""

from __future__ import annotations

import _compat_pickle
import collections
import importlib
import io
import mmap as _mmap
import os
import pickle
import struct
import sys
import zipfile
import zlib
from typing import Any

import ml_dtypes
import numpy as np

__all__ = ["CheckpointError", "ForbiddenGlobalError", "PickledNamespace", "load_torch_file", "release_pages"]

_CRC_CHUNK = 1 << 26  # bytes per CRC step of a memory-mapped record (its pages are dropped after each step)


class CheckpointError(ValueError):
    """A checkpoint could not be read: the message names the file and the problem (one line)."""


class ForbiddenGlobalError(CheckpointError):
    """The pickle references a global outside the allow-list (it was not imported or called)."""


# torch storage class name -> numpy dtype of one element
_STORAGE_DTYPES: dict[str, np.dtype] = {
    "FloatStorage": np.dtype(np.float32),
    "DoubleStorage": np.dtype(np.float64),
    "HalfStorage": np.dtype(np.float16),
    "BFloat16Storage": np.dtype(ml_dtypes.bfloat16),
    "LongStorage": np.dtype(np.int64),
    "IntStorage": np.dtype(np.int32),
    "ShortStorage": np.dtype(np.int16),
    "CharStorage": np.dtype(np.int8),
    "ByteStorage": np.dtype(np.uint8),
    "BoolStorage": np.dtype(np.bool_),
    "ComplexFloatStorage": np.dtype(np.complex64),
    "ComplexDoubleStorage": np.dtype(np.complex128),
    "UntypedStorage": np.dtype(np.uint8),  # numel counts bytes
}

# torch dtype objects (e.g. 'torch float32', an argument of _rebuild_tensor_v3) -> numpy dtype
_TORCH_DTYPES: dict[str, np.dtype] = {
    **{n: np.dtype(np.float32) for n in ("float32", "float")},
    **{n: np.dtype(np.float64) for n in ("float64", "double")},
    **{n: np.dtype(np.float16) for n in ("float16", "half")},
    "bfloat16": np.dtype(ml_dtypes.bfloat16),
    **{n: np.dtype(np.int64) for n in ("int64", "long")},
    **{n: np.dtype(np.int32) for n in ("int32", "int")},
    **{n: np.dtype(np.int16) for n in ("int16", "short")},
    "int8": np.dtype(np.int8), "uint8": np.dtype(np.uint8), "bool": np.dtype(np.bool_),
    "complex64": np.dtype(np.complex64), "complex128": np.dtype(np.complex128),
}


class PickledNamespace:
    """Inert stand-in for ``argparse.Namespace``: only holds the attributes the pickle sets."""

    def __init__(self, **kwargs: Any) -> None:
        self.__dict__.update(kwargs)

    def __repr__(self) -> str:
        inner = ", ".join(f"{k}={v!r}" for k, v in self.__dict__.items())
        return f"Namespace({inner})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, PickledNamespace) and vars(self) == vars(other)


class _StorageType:
    """What ``find_class('torch', 'FloatStorage')`` returns: a tag carrying the element dtype."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.dtype = _STORAGE_DTYPES[name]


class _TensorType:
    """Stand-in for ``torch.Tensor`` / ``torch.nn.Parameter`` as ``_rebuild_from_type_v2``'s new_type."""

    def __init__(self, name: str) -> None:
        self.name = name


def _as_array(storage: Any, what: str) -> np.ndarray:
    if not isinstance(storage, np.ndarray) or storage.ndim != 1:
        raise CheckpointError(f"{what}: tensor storage is not a loaded storage ({type(storage).__name__})")
    return storage


def _rebuild_tensor(storage: Any, storage_offset: int, size: tuple, stride: tuple, *_ignored: Any) -> np.ndarray:
    """numpy view/copy of ``storage[offset:]`` with torch (element) strides; contiguous -> view."""
    st = _as_array(storage, "_rebuild_tensor")
    size, stride, off = tuple(int(s) for s in size), tuple(int(s) for s in stride), int(storage_offset)
    if len(size) != len(stride) or off < 0 or any(s < 0 for s in size) or any(s < 0 for s in stride):
        raise CheckpointError(f"invalid tensor geometry size={size} stride={stride} offset={off}")
    numel = int(np.prod(size, dtype=np.int64))
    if numel == 0:
        return np.zeros(size, st.dtype)
    last = off + sum((n - 1) * s for n, s in zip(size, stride, strict=True))
    if last >= st.size:
        raise CheckpointError(f"tensor of size {size} stride {stride} offset {off} exceeds its storage "
                              f"of {st.size} elements")
    # contiguous (C-order) strides -> a plain reshape of a slice, sharing memory like torch does
    contig, acc = [], 1
    for n in reversed(size):
        contig.append(acc)
        acc *= n
    if all(n == 1 or s == c for n, s, c in zip(size, stride, reversed(contig), strict=True)):
        return st[off:off + numel].reshape(size)
    view = np.lib.stride_tricks.as_strided(st[off:], shape=size, strides=[s * st.itemsize for s in stride])
    return np.array(view)  # own the memory: strided views could overlap


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None,
                       metadata=None):
    return _rebuild_tensor(storage, storage_offset, size, stride)


def _rebuild_tensor_v3(storage, storage_offset, size, stride, requires_grad, backward_hooks, dtype,
                       metadata=None):
    # untyped (byte) storage + explicit element dtype
    if not isinstance(dtype, np.dtype):
        raise CheckpointError(f"_rebuild_tensor_v3 with unsupported dtype {dtype!r}")
    st = _as_array(storage, "_rebuild_tensor_v3").view(np.uint8)
    if st.size % dtype.itemsize:
        raise CheckpointError(f"storage of {st.size} bytes is not a whole number of {dtype} elements")
    return _rebuild_tensor(st.view(dtype), storage_offset, size, stride)


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None, *state):
    return data


def _rebuild_from_type_v2(func, new_type, args, state):
    if not isinstance(new_type, _TensorType):
        raise CheckpointError(f"_rebuild_from_type_v2 with unsupported type {new_type!r}")
    if func not in (_rebuild_tensor_v2, _rebuild_tensor_v3, _rebuild_tensor, _rebuild_parameter):
        raise CheckpointError(f"_rebuild_from_type_v2 with unsupported rebuild function {func!r}")
    return func(*args)


def _codecs_encode(text: str, encoding: str = "utf-8") -> bytes:
    # protocol-2 pickles write bytes as _codecs.encode(str, 'latin1'); allow only plain text codecs
    if encoding.lower().replace("_", "-") not in ("latin1", "latin-1", "iso-8859-1", "utf-8", "utf8", "ascii"):
        raise CheckpointError(f"_codecs.encode with codec {encoding!r} is not allowed")
    return text.encode(encoding)


def _numpy_globals() -> dict[tuple[str, str], Any]:
    """numpy scalar/array reconstructors (e.g. an epoch or best score saved as a numpy scalar)."""
    try:
        multiarray = importlib.import_module("numpy._core.multiarray")  # numpy >= 2
    except ImportError:  # pragma: no cover - numpy 1.x
        multiarray = importlib.import_module("numpy.core.multiarray")
    out: dict[tuple[str, str], Any] = {}
    # pickles name the module they were written with, whichever numpy reads them
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
        out[(mod, "scalar")] = multiarray.scalar
        out[(mod, "_reconstruct")] = multiarray._reconstruct
    out[("numpy", "dtype")] = np.dtype
    out[("numpy", "ndarray")] = np.ndarray
    return out


def _build_allowed() -> dict[tuple[str, str], Any]:
    allowed: dict[tuple[str, str], Any] = {
        ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
        ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
        ("torch._utils", "_rebuild_tensor_v3"): _rebuild_tensor_v3,
        ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
        ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter,
        ("torch._tensor", "_rebuild_from_type_v2"): _rebuild_from_type_v2,
        ("torch", "Tensor"): _TensorType("Tensor"),
        ("torch.nn.parameter", "Parameter"): _TensorType("Parameter"),
        ("collections", "OrderedDict"): collections.OrderedDict,
        ("argparse", "Namespace"): PickledNamespace,
        ("builtins", "set"): set,
        ("builtins", "frozenset"): frozenset,
        ("builtins", "slice"): slice,
        ("builtins", "complex"): complex,
        ("_codecs", "encode"): _codecs_encode,
    }
    for name in _STORAGE_DTYPES:
        allowed[("torch", name)] = _StorageType(name)
        allowed[("torch.storage", name)] = _StorageType(name)
    for tname, dtype in _TORCH_DTYPES.items():
        allowed[("torch", tname)] = dtype
    allowed.update(_numpy_globals())
    return allowed


_ALLOWED = _build_allowed()


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file: io.BufferedIOBase, path: str, load_storage) -> None:
        super().__init__(file, encoding="utf-8")
        self._path = path
        self._load_storage = load_storage
        self._storages: dict[str, np.ndarray] = {}

    def find_class(self, module: str, name: str) -> Any:
        # protocol-2 pickles from Python 2 naming ('__builtin__', 'copy_reg', ...), as pickle itself maps them
        key = _compat_pickle.NAME_MAPPING.get((module, name))
        if key is None:
            key = (_compat_pickle.IMPORT_MAPPING.get(module, module), name)
        try:
            return _ALLOWED[key]
        except KeyError:
            raise ForbiddenGlobalError(
                f"{self._path}: refusing to load global '{module}.{name}' (not a tensor/container type "
                "a model checkpoint needs; nothing was executed)") from None

    def persistent_load(self, pid: Any) -> Any:
        # ('storage', storage_type, key, location, numel)
        if not (isinstance(pid, tuple) and len(pid) >= 5 and pid[0] == "storage"):
            raise CheckpointError(f"{self._path}: unsupported persistent id {pid!r:.80}")
        stype, key, numel = pid[1], str(pid[2]), int(pid[4])
        if not isinstance(stype, _StorageType):
            raise CheckpointError(f"{self._path}: persistent id with non-storage type {stype!r:.80}")
        if key not in self._storages:
            self._storages[key] = self._load_storage(key, stype.dtype, numel)
        st = self._storages[key]
        if st.dtype != stype.dtype:  # the same bytes viewed with another dtype (rare, legal in torch)
            return st.view(np.uint8).view(stype.dtype)
        return st


def _zip_prefix(names: list[str], path: str) -> str:
    pkl = [n for n in names if n.endswith("data.pkl") and n.count("/") == 1]
    if len(pkl) != 1:
        raise CheckpointError(f"{path}: zip archive is not a torch checkpoint (no unique '<prefix>/data.pkl')")
    return pkl[0][: -len("data.pkl")]


def _swap_bytes(arr: np.ndarray) -> None:
    """Big-endian file -> native, in place (elements of 2/4/8 bytes; complex swaps each half)."""
    size = arr.itemsize // 2 if arr.dtype.kind == "c" else arr.itemsize
    if size > 1:
        arr.view(np.dtype(f"u{size}")).byteswap(inplace=True)


def _describe_start(path: str) -> str:
    with open(path, "rb") as f:
        head = f.read(512)
    if head.startswith(b"PK"):
        return "zip archive is truncated or corrupt (no valid central directory)"
    if len(head) >= 262 and head[257:262] == b"ustar":
        return "legacy tar torch format (torch < 0.4) is not supported; re-save it with a recent torch"
    if head[:1] == b"\x80":
        return ("legacy non-zip torch format (torch < 1.6, or _use_new_zipfile_serialization=False) is not "
                "supported; re-save it with torch.save in a recent torch")
    if not head:
        return "file is empty"
    return "not a torch checkpoint (neither a zip archive nor a pickle)"


def _page_range(mm: _mmap.mmap, arr: np.ndarray) -> tuple[int, int] | None:
    """(start, length) of the whole pages of ``mm`` that ``arr``'s bytes touch, or None if it is not in ``mm``."""
    base = np.frombuffer(mm, np.uint8).ctypes.data
    lo = arr.ctypes.data - base
    hi = lo + arr.nbytes
    if lo < 0 or hi > len(mm) or arr.nbytes == 0:
        return None
    start = lo - lo % _mmap.PAGESIZE
    return start, min(len(mm), hi) - start


def release_pages(arr: np.ndarray) -> None:
    """Drop the resident pages behind ``arr`` when it is a view of a memory-mapped checkpoint (``mmap=True``).

    The mapping is read-only and file-backed, so the pages leave this process's RSS (the page cache keeps them)
    and a later read faults them back in from the file; a no-op for any other array."""
    base = arr
    while isinstance(base, np.ndarray) and base.base is not None:
        base = base.base
    if isinstance(base, memoryview):  # np.frombuffer(mmap) keeps the mapping behind a memoryview
        base = base.obj
    if isinstance(base, _mmap.mmap) and hasattr(base, "madvise"):
        r = _page_range(base, arr)
        if r is not None:
            base.madvise(_mmap.MADV_DONTNEED, *r)


def _record_offset(fp, info: zipfile.ZipInfo, path: str, name: str) -> int:
    """File offset of a stored member's data (after its local header)."""
    fp.seek(info.header_offset)
    head = fp.read(30)
    if len(head) != 30 or head[:4] != b"PK\x03\x04":
        raise CheckpointError(f"{path}: storage record '{name}' has no valid local header (corrupt file)")
    name_len, extra_len = struct.unpack("<HH", head[26:30])
    return info.header_offset + 30 + name_len + extra_len


def _mapped_record(mm: _mmap.mmap, fp, info: zipfile.ZipInfo, path: str, name: str) -> np.ndarray:
    """A stored record as a read-only uint8 view of the mapping, its CRC checked chunk by chunk (pages dropped
    after each chunk, so the check never holds the record resident)."""
    off = _record_offset(fp, info, path, name)
    if off + info.file_size > len(mm):
        raise CheckpointError(f"{path}: storage record '{name}' is truncated")
    view = np.frombuffer(mm, np.uint8, count=info.file_size, offset=off)
    crc = 0
    for a in range(0, info.file_size, _CRC_CHUNK):
        chunk = view[a:a + _CRC_CHUNK]
        crc = zlib.crc32(chunk, crc)
        release_pages(chunk)
    if crc != info.CRC:
        raise CheckpointError(f"{path}: storage record '{name}' fails its CRC check (corrupt file)")
    return view


def load_torch_file(path: str | os.PathLike, mmap: bool = False) -> Any:
    """Load a ``torch.save`` zip file into plain Python containers holding numpy arrays.

    ``mmap=True``: every stored (uncompressed) little-endian record becomes a read-only view of a memory map
    of the file instead of a copy in memory, so only what is read is resident, and :func:`release_pages` drops
    it again (what ``load_model`` does tensor by tensor); compressed or byte-swapped records are read as usual.

    Raises ``CheckpointError`` (one line: file + problem) for a missing, truncated, corrupt, legacy-format
    or otherwise unreadable file, and ``ForbiddenGlobalError`` when the pickle names a global outside the
    allow-list.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CheckpointError(f"{path}: no such file")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"{path}: {_describe_start(path)}")
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
            prefix = _zip_prefix(names, path)
            byteorder = "little"
            if prefix + "byteorder" in names:
                byteorder = zf.read(prefix + "byteorder").decode("ascii", "replace").strip()
            if byteorder not in ("little", "big"):
                raise CheckpointError(f"{path}: unknown byteorder record {byteorder!r}")
            swap = byteorder != sys.byteorder
            mm = None
            if mmap and not swap:
                with open(path, "rb") as raw:
                    mm = _mmap.mmap(raw.fileno(), 0, access=_mmap.ACCESS_READ)

            def load_storage(key: str, dtype: np.dtype, numel: int) -> np.ndarray:
                name = f"{prefix}data/{key}"
                try:
                    info = zf.getinfo(name)
                except KeyError:
                    raise CheckpointError(f"{path}: storage record '{name}' is missing") from None
                nbytes = numel * dtype.itemsize
                if info.file_size < nbytes:
                    raise CheckpointError(f"{path}: storage record '{name}' holds {info.file_size} bytes, "
                                          f"expected {nbytes} ({numel} x {dtype})")
                if mm is not None and info.compress_type == zipfile.ZIP_STORED and not info.flag_bits & 1:
                    return _mapped_record(mm, zf.fp, info, path, name)[:nbytes].view(dtype)
                buf = np.empty(nbytes, np.uint8)
                with zf.open(info) as f:  # reads the whole record, so zipfile checks its CRC
                    got = f.readinto(memoryview(buf))
                    if got != nbytes:
                        raise CheckpointError(f"{path}: storage record '{name}' is truncated")
                    f.read()  # consume the rest (padding) so a bad CRC is detected
                arr = buf.view(dtype)
                if swap:
                    _swap_bytes(arr)
                return arr

            with zf.open(prefix + "data.pkl") as f:
                data = f.read()
            return _RestrictedUnpickler(io.BytesIO(data), path, load_storage).load()
    except CheckpointError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError) as e:
        raise CheckpointError(f"{path}: corrupt or truncated checkpoint ({type(e).__name__}: {e})") from None
    except (pickle.UnpicklingError, ValueError, TypeError, AttributeError, IndexError, KeyError) as e:
        raise CheckpointError(f"{path}: invalid pickle in data.pkl ({type(e).__name__}: {e})") from None
