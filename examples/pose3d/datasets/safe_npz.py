"""Load ``.npz`` files that may hold pickled objects without ever running code from them.

The field's Human3.6M files store Python dicts inside object arrays, so ``np.load``
needs ``allow_pickle=True``, and unpickling an untrusted file can call any importable
function (``os.system``, ``builtins.exec``, ...). Here each member's ``.npy`` header is
read by numpy; plain arrays are read with ``allow_pickle=False``, and object arrays go
through :class:`RestrictedUnpickler`, which resolves only the handful of numpy globals
an array needs. The result is then walked to check it holds nothing but ``dict``,
``list``, ``tuple``, ``str``, numbers, ``None`` and non-object numpy arrays.
"""

from __future__ import annotations

import io
import pickle
import zipfile
import zlib
from pathlib import Path

import numpy as np
from numpy.lib import format as npy_format

from examples.pose3d.errors import InputError

__all__ = ["UnsafePickleError", "RestrictedUnpickler", "load_npz", "read_plain_npz", "safe_loads"]

#: Deepest nesting of containers accepted in a pickled member (real files: about 4).
MAX_DEPTH = 64
#: What a damaged archive raises while it is opened or a member is read.
_ARCHIVE_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, ValueError, OSError)


class UnsafePickleError(InputError):
    """A pickle referenced a global or produced an object outside the allowed types."""


def read_plain_npz(path: str | Path, what: str = "npz file") -> dict[str, np.ndarray]:
    """Every member of a plain-array ``.npz`` (``allow_pickle=False``), as arrays.

    Raises:
        FileNotFoundError: No such file.
        InputError: Not an npz archive (empty, truncated, corrupted) or a member holds
            pickled objects; the message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    if path.stat().st_size == 0:
        raise InputError(f"{what} {path} is empty (0 bytes)")
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise InputError(f"{what} {path} is a single .npy array, expected an .npz archive")
        with data:
            return {k: data[k] for k in data.files}
    except InputError:
        raise
    except ValueError as exc:
        if "pickle" in str(exc):
            raise InputError(
                f"{what} {path} holds pickled objects; expected plain arrays only"
            ) from None
        raise InputError(f"{what} {path} cannot be read as an .npz archive: {exc}") from None
    except FileNotFoundError:
        raise
    except _ARCHIVE_ERRORS as exc:
        raise InputError(
            f"{what} {path} is not a readable .npz archive (truncated or corrupted: "
            f"{type(exc).__name__}: {exc})"
        ) from None


# (module, name) pairs a pickled numpy array, dtype or scalar refers to; both the
# numpy 1.x (``numpy.core``) and 2.x (``numpy._core``) spellings.
_ALLOWED_GLOBALS = {
    (mod, name)
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray")
    for name in ("_reconstruct", "scalar")
} | {
    # Protocol-5 pickles rebuild arrays from a raw buffer (dtype, shape, order only).
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    # Protocol-2 pickles (Python 2 era files) spell bytes as _codecs.encode(str, "latin1").
    ("_codecs", "encode"),
}

_PLAIN = (str, bytes, int, float, complex, bool, type(None))


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that resolves only numpy's array/dtype/scalar reconstructors."""

    def find_class(self, module: str, name: str) -> object:
        if (module, name) in _ALLOWED_GLOBALS:
            return super().find_class(module, name)
        raise UnsafePickleError(
            f"refusing to unpickle {module}.{name}: only dict, list, tuple, str, numbers "
            "and numpy arrays/dtypes are allowed in these files"
        )

    def persistent_load(self, pid: object) -> object:
        raise UnsafePickleError("refusing a pickle with persistent ids")


def _check_tree(obj: object, where: str, depth: int = 0) -> None:
    if depth > MAX_DEPTH:
        raise UnsafePickleError(f"{where[:80]}...: nested more than {MAX_DEPTH} levels deep")
    if isinstance(obj, _PLAIN) or isinstance(obj, np.generic) and obj.dtype != object:
        return
    if isinstance(obj, np.ndarray):
        if obj.dtype.hasobject:
            for i, item in enumerate(obj.ravel()):
                _check_tree(item, f"{where}[{i}]", depth + 1)
        return
    if isinstance(obj, dict):
        for key, value in obj.items():
            if not isinstance(key, (str, int)):
                raise UnsafePickleError(f"{where}: dict key of type {type(key).__name__}")
            _check_tree(value, f"{where}[{key!r}]", depth + 1)
        return
    if isinstance(obj, (list, tuple)):
        for i, item in enumerate(obj):
            _check_tree(item, f"{where}[{i}]", depth + 1)
        return
    raise UnsafePickleError(f"{where}: object of disallowed type {type(obj).__name__}")


def safe_loads(data: bytes, where: str = "pickle") -> object:
    """Unpickle ``data`` with :class:`RestrictedUnpickler` and check the resulting tree.

    Raises:
        UnsafePickleError: On any disallowed global or object type.
    """
    try:
        obj = RestrictedUnpickler(io.BytesIO(data), encoding="latin1").load()
    except UnsafePickleError as exc:
        raise UnsafePickleError(f"{where}: {exc}") from None
    except Exception as exc:  # a corrupt stream: still never executed anything
        raise UnsafePickleError(f"{where}: unreadable pickle ({exc})") from None
    _check_tree(obj, where)
    return obj


def _unwrap(obj: object) -> object:
    # np.savez stores a dict as a 0-d object array: hand back the dict itself.
    if isinstance(obj, np.ndarray) and obj.dtype.hasobject and obj.shape == ():
        return obj.item()
    return obj


def load_npz(path: str | Path, keys: list[str] | None = None) -> dict[str, object]:
    """Read an ``.npz`` safely.

    Args:
        path: The file.
        keys: Members to read (default all); a missing one is a ``KeyError``.

    Returns:
        ``key -> numpy array`` for plain members, or the unpickled (checked) object for
        object members (a 0-d object array is unwrapped to what it holds).

    Raises:
        UnsafePickleError: If a pickled member holds a disallowed global or type.
        ValueError: If the file is not an npz archive.
    """
    path = Path(path)
    try:
        archive = zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        raise InputError(f"{path}: not an .npz archive (empty, truncated or corrupted)") from None
    out: dict[str, object] = {}
    with archive:
        members = {n[:-4]: n for n in archive.namelist() if n.endswith(".npy")}
        wanted = list(members) if keys is None else keys
        for key in wanted:
            if key not in members:
                raise MissingArrayError(f"{path}: no array {key!r}; the file has {sorted(members)}")
            try:
                with archive.open(members[key]) as f:
                    raw = f.read()
                out[key] = _read_member(raw, f"{path.name}:{key}")
            except UnsafePickleError:
                raise
            except _ARCHIVE_ERRORS as exc:
                raise InputError(
                    f"{path}: member {key!r} cannot be read (truncated or corrupted: "
                    f"{type(exc).__name__}: {exc})"
                ) from None
    return out


class MissingArrayError(InputError, KeyError):
    """An npz lacks a member the reader needs."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def _read_member(raw: bytes, where: str) -> object:
    buf = io.BytesIO(raw)
    version = npy_format.read_magic(buf)
    if version == (1, 0):
        shape, fortran, dtype = npy_format.read_array_header_1_0(buf)
    else:
        shape, fortran, dtype = npy_format.read_array_header_2_0(buf)
    if not dtype.hasobject:
        buf.seek(0)
        return npy_format.read_array(buf, allow_pickle=False)
    # numpy writes object arrays as one pickle of the whole array after the header.
    return _unwrap(safe_loads(raw[buf.tell() :], where))
