"""PyBullet and its DIRECT connections, made and closed in one place."""

from __future__ import annotations

import pybullet as pb

__all__ = ["connect_direct", "disconnect", "pb"]


def connect_direct() -> int:
    return int(pb.connect(pb.DIRECT))


def disconnect(client: int) -> None:
    if pb.isConnected(client):
        pb.disconnect(client)
