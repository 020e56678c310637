"""The spherefast detection service: FAST-on-the-sphere over Eclipse Zenoh.

Modules: :mod:`service.codec` (wire formats), :mod:`service.config` (TOML + flags),
:mod:`service.pipeline` (per-camera worker threads), :mod:`service.node` (the Zenoh
session), :mod:`service.client` (``DetectorClient``), :mod:`service.cli`
(``spherefast-service``).
"""

__version__ = "0.1.0"
