"""Loopback helpers for commands that start servers of their own."""

from __future__ import annotations

import socket


def free_port(host: str = "127.0.0.1") -> int:
    """A port nothing listens on right now (the OS's pick); for servers that cannot take port 0."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])
