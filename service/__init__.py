"""The spherefast detection service: FAST-on-the-sphere over Eclipse Zenoh.

Installed as ``spherefast_service`` (built from the ``service/`` folder). Modules:
:mod:`~spherefast_service.codec` (wire formats, the raw-image decoder),
:mod:`~spherefast_service.config` (TOML + flags), :mod:`~spherefast_service.zenoh_config`
(how a session opens), :mod:`~spherefast_service.keys` (key expressions),
:mod:`~spherefast_service.pipeline` (per-camera worker threads),
:mod:`~spherefast_service.node` (the Zenoh session), :mod:`~spherefast_service.client`
(``DetectorClient``; loads neither Warp nor the detector), :mod:`~spherefast_service.cli`
(``spherefast-service``). Documentation: docs/service.md, docs/wire-format.md.
"""

import importlib.metadata as _metadata

try:  # the installed distribution's metadata (pyproject.toml) is the one source
    __version__ = _metadata.version("spherefast")
except _metadata.PackageNotFoundError:  # a source tree used without installing it
    __version__ = "0+unknown"
