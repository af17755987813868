"""The live front end: results served to Foxglove over its WebSocket protocol (``server``).

It meets the other front ends (``app/api``, ``app/viewer``) only through ``app/service`` and
imports neither; ``app/cli`` (``shapespace track --live``) starts it.
"""

from __future__ import annotations

from shapespace.app.live.server import LiveResults

__all__ = ["LiveResults"]
