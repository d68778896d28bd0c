"""Loopback test of robot_link.transport: two Zenoh sessions on tcp/127.0.0.1."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

import zenoh  # noqa: E402  (a core dependency: missing means a broken install)

from robot_link import hg_codec as h  # noqa: E402
from robot_link import transport as t  # noqa: E402


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_link_config_validation():
    with pytest.raises(t.LinkConfigError):
        t.LinkConfig(mode="router")
    with pytest.raises(t.LinkConfigError):
        t.LinkConfig(mode="client")
    with pytest.raises(t.LinkConfigError):
        t.LinkConfig(listen_endpoints="tcp/127.0.0.1:7447")
    with pytest.raises(t.LinkConfigError):
        t.LinkConfig(connect_endpoints=("127.0.0.1:7447",))
    cfg = t.build_config(t.LinkConfig(listen_endpoints=["tcp/127.0.0.1:7447"]))
    assert "false" in cfg.get_json("scouting/multicast/enabled")
    assert "tcp/127.0.0.1:7447" in cfg.get_json("listen/endpoints")


@pytest.mark.timeout(60)
@pytest.mark.parametrize("connector_mode", ["peer", "client"])
def test_lowstate_over_loopback(connector_mode):
    port = _free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    listener = t.open_session(t.LinkConfig(mode="peer", listen_endpoints=(endpoint,)))
    try:
        connector = t.open_session(t.LinkConfig(mode=connector_mode, connect_endpoints=(endpoint,)))
        try:
            stats = h.CodecStats()
            key = h.key_expr(h.TOPIC_LOWSTATE)
            sub = t.LatestSubscriber(listener, key, decode=lambda p: h.safe_decode_arm_state(p, stats))
            pub = t.BytesPublisher(connector, key)
            state = h.LowState(tick_ms=42, q_rad=np.arange(h.NUM_MOTORS) * 0.01)
            got = None
            deadline = time.monotonic() + 20.0
            while got is None and time.monotonic() < deadline:  # declarations propagate asynchronously
                pub.put(h.encode_low_state(state))
                pub.put(b"\x00\x01\x00\x00garbage")  # counted, never replaces the good sample
                got = sub.wait_newer(0, timeout_s=0.1)
            assert got is not None, "no sample received over loopback"
            np.testing.assert_allclose(got.value.q_rad, np.arange(15, 22) * 0.01, rtol=1e-6)
            assert got.value.tick_ms == 42
            time.sleep(0.1)
            assert stats.malformed >= 1 and stats.ok >= 1
            assert isinstance(sub.latest().value, h.ArmState)
            pub.close()
            sub.close()
        finally:
            connector.close()
    finally:
        listener.close()


def test_client_without_reachable_endpoint_fails():
    port = _free_tcp_port()
    link = t.LinkConfig(mode="client", connect_endpoints=(f"tcp/127.0.0.1:{port}",), connect_timeout_ms=200)
    with pytest.raises(t.SessionOpenError):
        t.open_session(link)
