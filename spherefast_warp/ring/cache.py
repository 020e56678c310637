"""On-disk cache of built ring tables, keyed by everything that determines them.

The key hashes the camera model (class and parameters), the ring mode and its settings,
the user mask, the requested layout, and the source code of the ring package's build
stages and of the camera model's classes, so a code change never serves a stale table.

Location: the ``cache`` argument of :func:`spherefast_warp.ring.build_lut` when it is a
path, else ``$SPHEREFAST_CACHE_DIR`` (``off`` disables caching), else
``$XDG_CACHE_HOME/spherefast/lut`` (``~/.cache/spherefast/lut``).

Reliability: an entry is written to a temporary file, flushed and fsynced, renamed over
the key's path (atomic, safe for concurrent builders) and the folder is fsynced, so a
crash leaves the old entry or the new one, never half of one. An entry that cannot be
read back whole (zero-length, truncated, bit-flipped: the zip CRC fails; or not what the
key asked for) is a cache miss: it is removed, rebuilt and replaced.

Size: the folder holds at most ``$SPHEREFAST_CACHE_MAX_MB`` megabytes (10**6 bytes,
default :data:`DEFAULT_MAX_MB`) of entries. A hit touches its entry's mtime; after a
store the least recently used entries go first.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import logging
import math
import os
import re
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..camera.base import CameraModel
from ..errors import ParameterError
from . import fixed_point, geometry, layouts, radial
from .layouts import RingLUT
from .radial import RadialTable

#: Bump when the stored format changes.
FORMAT_VERSION = 3
#: Size cap of the cache folder when ``SPHEREFAST_CACHE_MAX_MB`` is not set, megabytes.
DEFAULT_MAX_MB = 512
MB = 1_000_000
#: Only files named like an entry are ever read, counted or removed: the folder may be one
#: the user shares with other files (``SPHEREFAST_CACHE_DIR=~/data``).
_ENTRY = re.compile(r"[0-9a-f]{32}\.npz")
_TMP_PREFIX, _TMP_SUFFIX = ".spherefast-", ".tmp"
#: A temporary file this old was left by a writer that died; eviction removes it.
_STALE_TMP_S = 3600.0

_log = logging.getLogger(__name__)

CacheArg = bool | str | os.PathLike | None


@dataclass(frozen=True)
class CacheInfo:
    """What a cache folder holds.

    Attributes:
        folder: the folder, or None when caching is off.
        entries: number of stored tables.
        bytes: their total size on disk.
        cap_bytes: the size cap (``SPHEREFAST_CACHE_MAX_MB``), bytes.
    """

    folder: Path | None
    entries: int
    bytes: int
    cap_bytes: int


def cache_dir(cache: CacheArg = None) -> Path | None:
    """The cache folder for ``build_lut``'s ``cache`` argument, or None when disabled."""
    if cache is False:
        return None
    if isinstance(cache, (str, os.PathLike)) and not isinstance(cache, bool):
        return Path(cache)
    env = os.environ.get("SPHEREFAST_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in ("", "off", "0", "false", "no") else Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "spherefast" / "lut"


def cache_cap_bytes() -> int:
    """The size cap from ``SPHEREFAST_CACHE_MAX_MB`` (megabytes, 0 = store nothing).

    Raises:
        ParameterError: the variable is set but is not a number >= 0.
    """
    text = os.environ.get("SPHEREFAST_CACHE_MAX_MB", "").strip()
    if not text:
        return DEFAULT_MAX_MB * MB
    try:
        mb = float(text)
    except ValueError:
        mb = math.nan
    if not (math.isfinite(mb) and mb >= 0):
        raise ParameterError(f"SPHEREFAST_CACHE_MAX_MB must be a number of MB >= 0, got {text!r}")
    return int(mb * MB)


def cache_key(
    model: CameraModel, ring: str, rc: float, k: float, mask: np.ndarray | None, layout: str
) -> str:
    """32 hex digits naming the table these arguments build (see the module docstring)."""
    mask_hash = "none"
    if mask is not None:
        bits = np.ascontiguousarray(np.asarray(mask) != 0)
        mask_hash = hashlib.sha256(bits.tobytes()).hexdigest()[:16]
    # the model class and its bases down to CameraModel (KMatrixModel, ...)
    classes = [c for c in type(model).__mro__ if issubclass(c, CameraModel)]
    model_modules = sorted({inspect.getmodule(c) or c for c in classes}, key=str)
    code = [geometry, fixed_point, radial, layouts, *model_modules]
    text = json.dumps(
        {
            "v": FORMAT_VERSION,
            "model": type(model).__qualname__,
            "fp": model.fingerprint(),
            "size": list(model.size_hw),
            "ring": ring,
            "rc": rc,
            "k": k,
            "mask": mask_hash,
            "layout": layout,
            "code": _source_hash(code),
        },
        sort_keys=True,
    )
    return hashlib.sha256(text.encode()).hexdigest()[:32]


@dataclass(frozen=True)
class LutCache:
    """One cache folder and its size cap; :meth:`open` resolves them from the arguments."""

    folder: Path
    cap_bytes: int

    @classmethod
    def open(cls, cache: CacheArg = None) -> LutCache | None:
        """The cache for ``build_lut``'s ``cache`` argument, or None when caching is off.

        Raises:
            ParameterError: ``SPHEREFAST_CACHE_MAX_MB`` is not a number >= 0.
        """
        folder = cache_dir(cache)
        return None if folder is None else cls(folder, cache_cap_bytes())

    def path(self, key: str) -> Path:
        return self.folder / f"{key}.npz"

    def load(self, key: str) -> RingLUT | None:
        """The stored table of ``key`` (its mtime touched), or None on a miss."""
        path = self.path(key)
        try:
            lut = _read_entry(path, key)
        except FileNotFoundError:
            return None
        except Exception as exc:
            # The entry is bytes from disk that a crash, a full disk or a bad sector may
            # have damaged; zipfile and NumPy report that with a dozen exception types
            # (EOFError, BadZipFile, zlib.error, NotImplementedError for a flipped
            # compression field, ...). Whatever the type, the entry is a miss.
            _log.warning(
                "damaged LUT cache entry %s (%s: %s), rebuilding", path, type(exc).__name__, exc
            )
            _unlink(path)
            return None
        try:
            os.utime(path)  # least recently used goes first
        except OSError:
            pass
        return lut

    def store(self, key: str, lut: RingLUT) -> None:
        """Write ``lut`` under ``key`` atomically and durably, then evict down to the cap.

        A table larger than the cap is not stored; a read-only or full disk only costs
        the next build.
        """
        meta = {
            "format": FORMAT_VERSION,
            "key": key,
            "ring": lut.ring,
            "rc": lut.rc,
            "k": lut.k,
            "size_hw": list(lut.size_hw),
            "layout": lut.layout,
            "max_error_px": lut.max_error_px,
        }
        arrays = {"packed": lut.packed, "mask": lut.mask}
        if lut.radial is not None:
            r = lut.radial
            meta.update(handedness=r.handedness, step=r.step, check_error_px=r.check_error_px)
            arrays.update(radial_table=r.table, radial_centre=r.centre_xy, radial_b=r.b)
        if sum(a.nbytes for a in arrays.values()) > self.cap_bytes:
            return
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            _write_durably(self.path(key), meta, arrays)
        except OSError:
            return
        self.evict(keep=key)

    def evict(self, keep: str | None = None) -> None:
        """Remove least recently used entries until the folder fits the cap.

        ``keep`` (the entry just stored) goes last. Temporary files left by writers that
        died are removed too.
        """
        entries = _entries(self.folder)
        entries.sort(key=lambda e: (e[0].stem == keep, e[2]))
        total = sum(size for _, size, _ in entries)
        for path, size, _ in entries:
            if total <= self.cap_bytes:
                break
            _unlink(path)
            total -= size
        now = time.time()
        for tmp in self.folder.glob(f"{_TMP_PREFIX}*{_TMP_SUFFIX}"):
            try:
                if now - tmp.stat().st_mtime > _STALE_TMP_S:
                    tmp.unlink()
            except OSError:
                pass

    def info(self) -> CacheInfo:
        entries = _entries(self.folder)
        return CacheInfo(self.folder, len(entries), sum(e[1] for e in entries), self.cap_bytes)

    def clear(self) -> CacheInfo:
        """Remove every entry and temporary file; returns what was removed."""
        removed = [(path, size) for path, size, _ in _entries(self.folder) if _unlink(path)]
        for tmp in self.folder.glob(f"{_TMP_PREFIX}*{_TMP_SUFFIX}"):
            _unlink(tmp)
        return CacheInfo(self.folder, len(removed), sum(s for _, s in removed), self.cap_bytes)


def cache_info(cache: CacheArg = None) -> CacheInfo:
    """Folder, entry count, bytes and cap of the LUT cache (``cache`` as for ``build_lut``).

    Raises:
        ParameterError: ``SPHEREFAST_CACHE_MAX_MB`` is not a number >= 0.

    Example:
        >>> import tempfile
        >>> from spherefast_warp.ring import cache_info
        >>> cache_info(tempfile.mkdtemp()).entries
        0
    """
    store = LutCache.open(cache)
    if store is None:
        return CacheInfo(None, 0, 0, cache_cap_bytes())
    return store.info()


def cache_clear(cache: CacheArg = None) -> CacheInfo:
    """Remove every stored table; returns the folder, entries and bytes removed.

    Raises:
        ParameterError: ``SPHEREFAST_CACHE_MAX_MB`` is not a number >= 0.
    """
    store = LutCache.open(cache)
    if store is None:
        return CacheInfo(None, 0, 0, cache_cap_bytes())
    return store.clear()


def _read_entry(path: Path, key: str) -> RingLUT:
    """The table stored at ``path``; raises on anything short of a whole, matching entry."""
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        if meta.get("format") != FORMAT_VERSION or meta.get("key") != key:
            raise ValueError(f"entry is for format {meta.get('format')}, key {meta.get('key')}")
        h, w = (int(v) for v in meta["size_hw"])
        layout = meta["layout"]
        packed, mask = z["packed"], z["mask"]
        _expect(packed, _packed_shape(layout, h * w), np.int32, "packed")
        _expect(mask, (h, w), np.uint8, "mask")
        table = None
        if "radial_table" in z:
            table = RadialTable(
                table=z["radial_table"],
                centre_xy=z["radial_centre"],
                b=z["radial_b"],
                handedness=float(meta["handedness"]),
                step=float(meta["step"]),
                check_error_px=float(meta["check_error_px"]),
            )
            _expect(table.table, (len(table.table), 6), np.float64, "radial_table")
            _expect(table.centre_xy, (2,), np.float64, "radial_centre")
            _expect(table.b, (2, 2), np.float64, "radial_b")
        elif layout == "radial":
            raise ValueError("radial entry without its table")
        return RingLUT(
            ring=meta["ring"],
            rc=float(meta["rc"]),
            k=float(meta["k"]),
            size_hw=(h, w),
            packed=packed,
            mask=mask,
            layout=layout,
            radial=table,
            max_error_px=float(meta["max_error_px"]),
            build_s=0.0,
        )


def _packed_shape(layout: str, pixels: int) -> tuple[int, int]:
    """The stored ``packed`` shape of ``layout`` (KeyError for an unknown layout)."""
    shapes = {"uniform": (1, 16), "affine": (pixels, 3), "exact": (pixels, 16), "radial": (1, 3)}
    return shapes[layout]


def _expect(a: np.ndarray, shape: tuple[int, ...], dtype: type, name: str) -> None:
    if a.shape != shape or a.dtype != dtype:
        raise ValueError(f"{name} is {a.dtype}{list(a.shape)}, expected {dtype}{list(shape)}")


def _write_durably(path: Path, meta: dict, arrays: dict[str, Any]) -> None:
    """Temp file, flush + fsync, rename over ``path``, fsync the folder."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=_TMP_PREFIX, suffix=_TMP_SUFFIX)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, meta=np.array(json.dumps(meta)), **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        _unlink(Path(tmp))
        raise
    _fsync_dir(path.parent)


def _fsync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (POSIX; a no-op where folders cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _entries(folder: Path) -> list[tuple[Path, int, float]]:
    """``(path, bytes, mtime)`` of every entry in ``folder`` (none if it does not exist)."""
    out: list[Any] = []
    try:
        names = os.listdir(folder)
    except OSError:
        return out
    for name in names:
        if not _ENTRY.fullmatch(name):
            continue
        path = folder / name
        try:
            st = path.stat()
        except OSError:  # removed by a concurrent evict
            continue
        out.append((path, st.st_size, st.st_mtime))
    return out


def _unlink(path: Path) -> bool:
    try:
        path.unlink()
    except OSError:
        return False
    return True


def _source_hash(modules: list) -> str:
    h = hashlib.sha256()
    for module in modules:
        try:
            h.update(inspect.getsource(module).encode())
        except (OSError, TypeError):
            h.update(repr(module).encode())
    return h.hexdigest()[:16]
