"""The Foxglove live server with a real WebSocket client (``websockets``) on 127.0.0.1:
channels advertised, a subscription receives the published verdict as JSON, another the
completed mesh (a SceneUpdate) of a result that has one."""

from __future__ import annotations

import asyncio
import json
import struct

import numpy as np
from shapespace.app.live.server import LiveResults
from shapespace.core.data.grasps import Grasp, Pose
from shapespace.core.robot.results import FrameResult


def _result():
    pose = Pose("grasp", np.array([0.1, 0.2, 0.3]), np.array([1.0, 0.0, 0.0, 0.0]))
    tetra = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]], float)
    return FrameResult(7, 2_000_000_000, "base_link", "cam", np.eye(4),
                       (Grasp("handle", (pose,)),), np.zeros((5, 3)), True, ("few points",),
                       0.5, 0.2, mesh_vertices=tetra,
                       mesh_faces=np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]),
                       observed=tetra, observed_rgb=np.full((4, 3), 200, np.uint8))


async def _client(live: LiveResults) -> tuple[set, dict]:
    import websockets

    url = f"ws://127.0.0.1:{live.port}"
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"]) as ws:
        channels: dict = {}
        while len(channels) < 6:
            msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
            if msg.get("op") == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
        verdict, mesh = channels["/shapespace/verdict"], channels["/shapespace/mesh"]
        assert mesh["schemaName"] == "foxglove.SceneUpdate"
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": 1, "channelId": verdict["id"]}, {"id": 2, "channelId": mesh["id"]}]}))
        await asyncio.sleep(0.3)
        live.publish(_result())
        got: dict = {}
        while len(got) < 2:
            data = await asyncio.wait_for(ws.recv(), 10)
            if isinstance(data, bytes) and data[0] == 1:  # message data
                sub, = struct.unpack_from("<I", data, 1)
                got[sub] = data[13:]
        assert len(got[2]) > 4 * 3 * 8  # the mesh's 4 vertices at least
        return set(channels), json.loads(got[1])


def test_live_server_publishes_results():
    live = LiveResults.start(port=0)
    try:
        topics, verdict = asyncio.run(_client(live))
    finally:
        live.stop()
    assert topics == {"/shapespace/grasps", "/shapespace/completed", "/tf",
                      "/shapespace/verdict", "/shapespace/mesh", "/shapespace/observed"}
    assert verdict["index"] == 7 and verdict["reasons"] == ["few points"]
    assert verdict["poses"] == ["handle/grasp"]
