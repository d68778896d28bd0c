"""Thin Zenoh 1.10 transport for the unitree_hg topics.

The robot's DDS topics reach Zenoh through zenoh-bridge-dds, which publishes each
sample's raw serialized bytes (encapsulation header + CDR body) under the key of
:func:`robot_link.hg_codec.key_expr` (reference README, last paragraph). This module
only moves bytes; :mod:`robot_link.hg_codec` turns them into messages.

Configuration is explicit (nothing from ``ZENOH_CONFIG`` or the environment):
``mode`` peer or client, ``listen/endpoints`` and ``connect/endpoints`` from the
arguments, multicast scouting off (no discovery of unrelated nodes on the LAN),
gossip scouting optional.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from typing import Callable, Generic, TypeVar

import zenoh

_T = TypeVar("_T")

#: Zenoh session modes this wrapper accepts (a robot-side router is not our job).
SESSION_MODES = ("peer", "client")


class TransportError(Exception):
    """Base class of the errors of this module."""


class LinkConfigError(TransportError, ValueError):
    """A link setting is invalid.

    Attributes:
        setting: name of the setting; value: the rejected value; reason: why.
    """

    def __init__(self, setting: str, value: object, reason: str) -> None:
        self.setting, self.value, self.reason = setting, value, reason
        super().__init__(f"{setting}={value!r}: {reason}")


class SessionOpenError(TransportError):
    """``zenoh.open`` failed (e.g. client mode with no reachable endpoint).

    Attributes:
        link: the :class:`LinkConfig` used; cause: the zenoh error text.
    """

    def __init__(self, link: "LinkConfig", cause: str) -> None:
        self.link, self.cause = link, cause
        super().__init__(f"cannot open zenoh session ({link}): {cause}")


@dataclass(frozen=True)
class LinkConfig:
    """Explicit Zenoh session settings.

    Attributes:
        mode: "peer" or "client".
        listen_endpoints: locators to listen on, e.g. ("tcp/0.0.0.0:7447",).
        connect_endpoints: locators to connect to, e.g. ("tcp/192.168.123.164:7447",).
        multicast_scouting: UDP multicast discovery (off by default).
        gossip_scouting: peer gossip discovery (off by default).
        connect_timeout_ms: per-attempt connect timeout (None: zenoh's default).
    """

    mode: str = "peer"
    listen_endpoints: tuple[str, ...] = ()
    connect_endpoints: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip_scouting: bool = False
    connect_timeout_ms: int | None = None

    def __post_init__(self) -> None:
        if self.mode not in SESSION_MODES:
            raise LinkConfigError("mode", self.mode, f"must be one of {SESSION_MODES}")
        for name in ("listen_endpoints", "connect_endpoints"):
            value = getattr(self, name)
            if isinstance(value, str):
                raise LinkConfigError(name, value, "must be a sequence of locators, not one string")
            value = tuple(value)
            for locator in value:
                proto, sep, address = str(locator).partition("/")
                if not sep or not proto or not address:
                    raise LinkConfigError(name, locator, "expected '<protocol>/<address>', e.g. tcp/127.0.0.1:7447")
            object.__setattr__(self, name, value)
        if self.mode == "client" and not self.connect_endpoints:
            raise LinkConfigError("connect_endpoints", (), "client mode needs at least one endpoint")
        if self.mode == "client" and self.listen_endpoints:
            raise LinkConfigError("listen_endpoints", self.listen_endpoints, "a client does not listen")
        if self.connect_timeout_ms is not None and self.connect_timeout_ms <= 0:
            raise LinkConfigError("connect_timeout_ms", self.connect_timeout_ms, "must be > 0")


def build_config(link: LinkConfig) -> zenoh.Config:
    """The :class:`zenoh.Config` for ``link`` (every value set explicitly via insert_json5)."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(link.mode))
    config.insert_json5("connect/endpoints", json.dumps(list(link.connect_endpoints)))
    if link.mode == "peer":
        config.insert_json5("listen/endpoints", json.dumps(list(link.listen_endpoints)))
    config.insert_json5("scouting/multicast/enabled", json.dumps(link.multicast_scouting))
    config.insert_json5("scouting/gossip/enabled", json.dumps(link.gossip_scouting))
    if link.connect_timeout_ms is not None:
        config.insert_json5("connect/timeout_ms", json.dumps(link.connect_timeout_ms))
    return config


def open_session(link: LinkConfig) -> zenoh.Session:
    """Open a Zenoh session with ``link``'s settings.

    Raises:
        SessionOpenError: zenoh refused the configuration or could not connect.
    """
    config = build_config(link)
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise SessionOpenError(link, str(exc)) from exc


@dataclass(frozen=True)
class Latest(Generic[_T]):
    """The latest sample of a subscription.

    Attributes:
        value: the payload bytes, or the decoder's result.
        received_monotonic_ns: ``time.monotonic_ns()`` in the receiving callback.
        seq: number of samples kept so far (1 for the first); gaps are not visible.
    """

    value: _T
    received_monotonic_ns: int
    seq: int


class LatestSubscriber(Generic[_T]):
    """Subscriber that keeps only the most recent sample (thread-safe).

    Zenoh calls :meth:`_on_sample` on its own thread; readers call :meth:`latest`
    or :meth:`wait_newer` from any thread.

    Args:
        session: an open zenoh session.
        key: key expression, e.g. ``hg_codec.key_expr(hg_codec.TOPIC_LOWSTATE)``.
        decode: optional ``bytes -> T | None`` run in the callback (e.g. a
            ``hg_codec.safe_decode_*`` helper bound to a CodecStats); a None result
            is dropped and does not replace the previous sample. Without it the value
            is the payload bytes.
    """

    def __init__(
        self, session: zenoh.Session, key: str, decode: Callable[[bytes], _T | None] | None = None
    ) -> None:
        self.key = key
        self._decode = decode
        self._cond = threading.Condition()
        self._latest: Latest[_T] | None = None
        self._seq = 0
        self._subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        now_ns = time.monotonic_ns()
        payload = sample.payload.to_bytes()
        value = payload if self._decode is None else self._decode(payload)
        if value is None:
            return
        with self._cond:
            self._seq += 1
            self._latest = Latest(value, now_ns, self._seq)
            self._cond.notify_all()

    def latest(self) -> Latest[_T] | None:
        """The most recent sample, or None before the first one."""
        with self._cond:
            return self._latest

    def wait_newer(self, after_seq: int, timeout_s: float) -> Latest[_T] | None:
        """The latest sample once its ``seq`` exceeds ``after_seq``; None on timeout."""
        with self._cond:
            self._cond.wait_for(lambda: self._latest is not None and self._latest.seq > after_seq, timeout_s)
            latest = self._latest
        return latest if latest is not None and latest.seq > after_seq else None

    def close(self) -> None:
        """Undeclare the subscription."""
        self._subscriber.undeclare()

    def __enter__(self) -> "LatestSubscriber[_T]":
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class BytesPublisher:
    """Publisher of serialized payloads on one key.

    Defaults suit a 500 Hz command stream: congestion control DROP (a late command is
    worthless; never block the control loop) and ``express`` (no batching delay).
    """

    def __init__(self, session: zenoh.Session, key: str, *, express: bool = True) -> None:
        self.key = key
        self._publisher = session.declare_publisher(
            key, congestion_control=zenoh.CongestionControl.DROP, express=express
        )

    def put(self, payload: bytes) -> None:
        """Publish ``payload`` (e.g. ``hg_codec.encode_low_cmd(cmd)``)."""
        self._publisher.put(payload)

    def close(self) -> None:
        """Undeclare the publisher."""
        self._publisher.undeclare()

    def __enter__(self) -> "BytesPublisher":
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
