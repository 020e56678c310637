"""The spherefast detection service: FAST-on-the-sphere over Eclipse Zenoh.

Modules: :mod:`service.codec` (wire formats, the raw-image decoder), :mod:`service.config`
(TOML + flags), :mod:`service.zenoh_config` (how a session opens), :mod:`service.keys`
(key expressions), :mod:`service.pipeline` (per-camera worker threads),
:mod:`service.node` (the Zenoh session), :mod:`service.client` (``DetectorClient``; loads
neither Warp nor the detector), :mod:`service.cli` (``spherefast-service``).
"""

__version__ = "0.1.0"
