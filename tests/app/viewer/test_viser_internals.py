"""The private parts of viser the viewer uses (``app/viewer/viser_internals.py``) still exist
in the installed viser: an upgrade that removes one fails here, naming the version, instead
of silently killing the latent map's clicks or the Origin check."""

from __future__ import annotations

import socket

import pytest
from shapespace.app.viewer.viser_internals import missing_internals, viser_version


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_real_viser_server_has_what_the_viewer_uses():
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    try:
        missing = missing_internals(server=server)
    finally:
        server.stop()
    assert not missing, f"viser {viser_version()} lacks: {', '.join(missing)}"


def test_the_check_can_fail():
    class Bare:
        pass

    missing = missing_internals(server=Bare(), client=Bare(), handle=Bare())
    assert len(missing) == 3
    assert any("_client_connect_cb" in m for m in missing)


def test_the_origin_check_refuses_a_viser_without_its_registry():
    from shapespace.app.viewer.origin import install_origin_check

    with pytest.raises(RuntimeError, match=f"viser {viser_version()}"):
        install_origin_check(object(), "127.0.0.1", 8080)
