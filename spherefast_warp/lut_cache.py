"""On-disk cache of built ring tables, keyed by everything that determines them.

The key hashes the camera model (class and parameters), the ring mode and its settings,
the user mask, the requested layout, and the source code of the ring, camera and LUT
modules, so a code change never serves a stale table. Location: the ``cache`` argument
of :func:`spherefast_warp.lut.build_lut` when it is a path, else
``$SPHEREFAST_CACHE_DIR`` (``off`` disables caching), else
``$XDG_CACHE_HOME/spherefast/lut`` (``~/.cache/spherefast/lut``).
Files are ``.npz`` written atomically (temp file + rename), safe for concurrent builders.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .camera.base import CameraModel

if TYPE_CHECKING:
    from .lut import RingLUT

#: Bump when the stored format changes.
FORMAT_VERSION = 2


def cache_dir(cache: bool | str | os.PathLike | None) -> Path | None:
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


def _source_hash(*objs) -> str:
    h = hashlib.sha256()
    for obj in objs:
        try:
            h.update(inspect.getsource(obj).encode())
        except (OSError, TypeError):
            h.update(repr(obj).encode())
    return h.hexdigest()[:16]


def cache_key(model: CameraModel, ring: str, rc: float, k: float, mask, layout: str) -> str:
    from . import lut, lut_radial, rings

    mask_hash = "none" if mask is None else hashlib.sha256(
        np.ascontiguousarray(np.asarray(mask) != 0).tobytes()).hexdigest()[:16]  # fmt: skip
    text = json.dumps({
        "v": FORMAT_VERSION, "model": type(model).__qualname__, "fp": model.fingerprint(),
        "size": list(model.size_hw), "ring": ring, "rc": rc, "k": k, "mask": mask_hash,
        "layout": layout,
        "code": _source_hash(rings, lut, lut_radial, inspect.getmodule(type(model))),
    }, sort_keys=True)  # fmt: skip
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def load_cached(key: str, cache) -> RingLUT | None:
    from .lut import RingLUT
    from .lut_radial import RadialTable

    folder = cache_dir(cache)
    if folder is None:
        return None
    path = folder / f"{key}.npz"
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            radial = None
            if "radial_table" in z:
                radial = RadialTable(
                    table=z["radial_table"], centre_xy=z["radial_centre"], b=z["radial_b"],
                    handedness=float(meta["handedness"]), step=float(meta["step"]),
                    check_error_px=float(meta["check_error_px"]),
                )  # fmt: skip
            return RingLUT(
                ring=meta["ring"], rc=float(meta["rc"]), k=float(meta["k"]),
                size_hw=tuple(meta["size_hw"]), packed=z["packed"], mask=z["mask"],
                layout=meta["layout"], radial=radial, max_error_px=float(meta["max_error_px"]),
                build_s=0.0,
            )  # fmt: skip
    except (OSError, KeyError, ValueError):
        return None


def store_cached(key: str, cache, lut: RingLUT) -> None:
    folder = cache_dir(cache)
    if folder is None:
        return
    meta = {"ring": lut.ring, "rc": lut.rc, "k": lut.k, "size_hw": list(lut.size_hw),
            "layout": lut.layout, "max_error_px": lut.max_error_px}  # fmt: skip
    arrays = {"packed": lut.packed, "mask": lut.mask}
    if lut.radial is not None:
        r = lut.radial
        meta.update(handedness=r.handedness, step=r.step, check_error_px=r.check_error_px)
        arrays.update(radial_table=r.table, radial_centre=r.centre_xy, radial_b=r.b)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            np.savez(f, meta=np.array(json.dumps(meta)), **arrays)
        os.replace(tmp, folder / f"{key}.npz")
    except OSError:
        pass  # a read-only or full disk only costs the next build
