"""A Zenoh session from the config's `zenoh` block (tracker/io/config.py ZenohConfig).

Every setting goes through Zenoh's own config keys (insert_json5), so what the block offers
is what Zenoh documents: endpoints, scouting, the transport lease, TLS under
transport/link/tls, the access_control block as it is, and any other key by path (json5).
"""

from __future__ import annotations

import json
import logging
import re

import zenoh

from tracker.errors import ConfigError
from tracker.io.config import ZenohConfig

log = logging.getLogger("armtrack.net")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ROLES = ("fusion", "camera")


def zenoh_settings(cfg: ZenohConfig, role: str) -> dict[str, object]:
    """Zenoh config key -> value for this node (role: 'fusion' listens on localhost by
    default, 'camera' connects there). Pure: the values a test can read back."""
    if role not in ROLES:
        raise ConfigError(f"role: expected one of {ROLES}, got {role!r}")
    listen = cfg.listen if cfg.listen is not None else ([DEFAULT_ENDPOINT] if role == "fusion" else [])
    connect = cfg.connect if cfg.connect is not None else ([DEFAULT_ENDPOINT] if role == "camera" else [])
    lease_ms = max(int(cfg.lease_s * 1000), 100)
    out: dict[str, object] = {
        "mode": cfg.mode,
        "listen/endpoints": listen,
        "connect/endpoints": connect,
        "scouting/multicast/enabled": cfg.multicast_scouting,
        "transport/link/tx/lease": lease_ms,
        # a host whose fusion node is not up yet (or restarting) retries often: it is back soon after
        "connect/retry": {"period_init_ms": 200, "period_max_ms": 1000, "period_increase_factor": 2},
    }
    if cfg.tls is not None:
        for k, v in cfg.tls.model_dump().items():
            if v is not None:
                out[f"transport/link/tls/{k}"] = v
    if cfg.access_control is not None:
        out["access_control"] = cfg.access_control
    out.update(cfg.json5)
    return out


def zenoh_error(exc: Exception) -> str:
    """Zenoh's message without the paths of its Rust source files."""
    return re.sub(r" at /\S+\.rs:\d+\.?", "", str(exc))


def zenoh_config(cfg: ZenohConfig, role: str) -> zenoh.Config:
    """The zenoh.Config of zenoh_settings; a key or value Zenoh refuses is a ConfigError
    naming it."""
    zc = zenoh.Config()
    for key, value in zenoh_settings(cfg, role).items():
        try:
            zc.insert_json5(key, json.dumps(value))
        except Exception as exc:  # noqa: BLE001 - zenoh raises ZError with its own message
            raise ConfigError(f"zenoh: Zenoh does not accept {key} = {json.dumps(value)}: {zenoh_error(exc)}") from None
    return zc


def open_session(cfg: ZenohConfig, role: str) -> zenoh.Session:
    try:
        return zenoh.open(zenoh_config(cfg, role))
    except ConfigError:
        raise
    except Exception as exc:  # noqa: BLE001 - e.g. the listen port is taken
        raise ConfigError(f"zenoh: cannot open a session ({zenoh_error(exc)}); check zenoh.listen / zenoh.connect") from None
