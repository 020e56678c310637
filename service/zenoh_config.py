"""How a Zenoh session is opened (the ``[zenoh]`` table), and the configuration error.

Kept apart from :mod:`spherefast_service.config` (cameras and detectors) so that the client and
``replay`` open sessions without loading the detector and Warp.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
MODES = ("peer", "client", "router")
#: The Zenoh key of the largest message a link reassembles; larger ones are dropped
#: (Zenoh's default is 1 GiB). The service sets it from its cameras (at least
#: :data:`MIN_RX_MESSAGE_BYTES`), so a client sending less never has a message dropped.
RX_MESSAGE_KEY = "transport/link/rx/max_message_size"
MIN_RX_MESSAGE_BYTES = 4 << 20


class ConfigError(ValueError):
    """A configuration file or flag is missing, malformed or inconsistent."""


@dataclass(frozen=True)
class ZenohSettings:
    """How to open the Zenoh session; None fields leave Zenoh's (or the file's) value.

    Attributes:
        mode: "peer", "client" or "router".
        listen, connect: endpoints such as ``tcp/127.0.0.1:7447``.
        config_file: a Zenoh JSON5 configuration, loaded first and passed through unchanged.
        multicast_scouting: turn UDP multicast discovery on or off.
        options: extra ``key/path -> JSON value`` insertions (``Config.insert_json5``).
    """

    mode: str | None = None
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] | None = None
    config_file: Path | None = None
    multicast_scouting: bool | None = None
    options: tuple[tuple[str, Any], ...] = ()

    def to_zenoh(
        self,
        *,
        default_mode: str = "peer",
        default_listen: Iterable[str] = (),
        defaults: Mapping[str, Any] | None = None,
    ) -> zenoh.Config:
        """Build the ``zenoh.Config``. Mode and listen defaults apply only when no config
        file is given; each of ``defaults`` (``key/path -> value``) applies unless the
        file or :attr:`options` sets that key to something other than Zenoh's default.

        Raises:
            ConfigError: the file does not load or a value is rejected by Zenoh.
        """
        try:
            if self.config_file is not None:
                conf = zenoh.Config.from_file(str(self.config_file))
                mode, listen = self.mode, self.listen
            else:
                conf = zenoh.Config()
                mode = self.mode or default_mode
                listen = self.listen
                if listen is None and mode != "client":  # a client never listens
                    listen = tuple(default_listen)
            if mode is not None:
                conf.insert_json5("mode", json.dumps(mode))
            if listen:
                conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
            if self.connect:
                conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
            if self.multicast_scouting is not None:
                conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
            for key, value in self.options:
                conf.insert_json5(key, json.dumps(value))
            given = {k for k, _ in self.options}
            for key, value in (defaults or {}).items():
                if key not in given and conf.get_json(key) == zenoh.Config().get_json(key):
                    conf.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise ConfigError(f"invalid Zenoh configuration: {exc}") from exc
        return conf
