"""Bus settings: robot name and Zenoh endpoints (loopback only by default)."""

from __future__ import annotations

import ipaddress
import re

from pydantic import Field, field_validator

from cans.config.base import Section

__all__ = ["BusConfig", "check_endpoints"]

_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream)/.+$")


def _is_unspecified(endpoint: str) -> bool:
    """True when the endpoint's host is the unspecified IPv4 or IPv6 address."""
    addr = endpoint.split("/", 1)[1].rsplit(":", 1)[0].strip("[]")
    if addr == "":  # "tcp/:7447" names no host: Zenoh binds every interface
        return True
    try:
        return ipaddress.ip_address(addr).is_unspecified
    except ValueError:
        return False


def check_endpoints(v: list[str]) -> list[str]:
    """``v`` unchanged when every entry is a Zenoh endpoint ``proto/address`` that names a
    host (never the unspecified address, which binds every interface).

    Raises
    ------
    ValueError
        The first bad endpoint, named.
    """
    for e in v:
        if not _ENDPOINT.match(e):
            raise ValueError(
                f"endpoint {e!r} is not of the form proto/address, e.g. tcp/127.0.0.1:7447"
            )
        if _is_unspecified(e):
            raise ValueError(
                f"endpoint {e!r} names the unspecified address (all interfaces); "
                "name an address explicitly"
            )
    return v


class BusConfig(Section):
    """Zenoh session settings. Multicast scouting and gossip are always off."""

    robot: str = Field(
        "r0", pattern=r"^[A-Za-z0-9_\-]+$", description="Robot name in key expressions"
    )
    mode: str = Field("peer", pattern=r"^(peer|client|router)$", description="Zenoh session mode")
    listen: list[str] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"],
        description="Endpoints this process listens on (loopback by default)",
    )
    connect: list[str] = Field(default_factory=list, description="Endpoints to connect to")
    max_message_bytes: int = Field(
        64 * 1024 * 1024, ge=1024, description="Largest message decoded, bytes"
    )

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        return check_endpoints(v)
