"""``shapespace serve``: its live-feed flags (each belongs to a kind of source, and a flag the
chosen source, or no source, would ignore is refused with a clear error, never dropped), and
the API's listening socket."""

from __future__ import annotations

import json
import socket

import numpy as np
import pytest
from _robot_bags import scene, write_ros2_bag
from shapespace.app.cli import build_parser
from shapespace.app.cli.serve import listen_socket, live_source
from shapespace.core.errors import InvalidInputError

RECORDING = ["--depth-topic", "/camera/depth/image_rect", "--info-topic",
             "/camera/depth/camera_info", "--base-frame", "base_link"]


def _source(*argv):
    args = build_parser(["serve"]).parse_args(["serve", *argv])
    return live_source(args)


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    return write_ros2_bag(tmp_path_factory.mktemp("serve") / "bag", scene(2))


@pytest.fixture(scope="module")
def pose(tmp_path_factory):
    path = tmp_path_factory.mktemp("pose") / "pose.json"
    path.write_text(json.dumps(np.eye(4).tolist()))
    return str(path)


@pytest.mark.parametrize("flag", [["--tolerance", "0.05"], ["--live-speed", "2"],
                                  ["--live-loop"], ["--mask-topic", "/m"]])
def test_recording_flags_without_a_source_are_refused(flag):
    with pytest.raises(InvalidInputError, match=f"{flag[0]} belongs to --live-source"):
        _source(*flag)


@pytest.mark.parametrize("flag", [["--mask-topic", "/m"], ["--live-speed", "2"],
                                  ["--tolerance", "0.05"], ["--live-loop"],
                                  ["--depth-topic", "/d"]])
def test_recording_flags_with_a_camera_are_refused(flag, pose):
    with pytest.raises(InvalidInputError, match=f"{flag[0]} belongs to a recording"):
        _source("--live-source", "realsense", "--camera-pose", pose, *flag)


def test_a_camera_pose_with_a_recording_is_refused(bag, pose):
    with pytest.raises(InvalidInputError, match="--camera-pose belongs to --live-source "
                       "realsense"):
        _source("--live-source", str(bag), *RECORDING, "--camera-pose", pose)


def test_the_flags_a_source_takes_reach_it(bag, pose):
    assert _source() is None
    src = _source("--live-source", str(bag), *RECORDING, "--tolerance", "0.05",
                  "--live-speed", "2", "--live-loop")
    assert (src.kind, src.tolerance_s, src.speed, src.loop) == ("recording", 0.05, 2.0, True)
    src = _source("--live-source", str(bag), *RECORDING)  # the defaults
    assert (src.tolerance_s, src.speed, src.loop) == (0.02, 1.0, False)
    cam = _source("--live-source", "realsense", "--camera-pose", pose)
    assert cam.kind == "realsense" and cam.base_frame == "base_link"


def test_the_api_socket_answers_a_kept_alive_connection_without_nagles_wait():
    # the accepted connection inherits TCP_NODELAY: a response's two writes leave at once
    # instead of the second waiting for the client's (40 ms delayed) acknowledgement
    server = listen_socket("127.0.0.1", 0)
    server.listen(1)
    with server, socket.create_connection(server.getsockname()) as client:
        conn, _ = server.accept()
        with conn:
            assert conn.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
            client.sendall(b"ping")
            assert conn.recv(4) == b"ping"


def test_a_port_in_use_is_a_clear_error():
    with listen_socket("127.0.0.1", 0) as taken:
        taken.listen(1)
        port = taken.getsockname()[1]
        with pytest.raises(InvalidInputError, match=f"cannot listen on 127.0.0.1:{port}"):
            listen_socket("127.0.0.1", port)
