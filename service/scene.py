"""The scene the harvesting stack describes: named obstacles in the pelvis frame, each with an
optional time to live.

``PUT /scene`` replaces it, ``DELETE /scene/{name}`` removes one, and the obstacles of an
admitted ``POST /reach`` are put into it by name. Every change (an expiry too) hands the
new obstacle list to ``on_change`` (the service rebuilds the runtime guard's collision
model there, off the control thread). Thread-safe.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterable

from arm.collision import Primitive, primitive_from_dict

log = logging.getLogger("g1reach.scene")

#: Most obstacles a scene may hold [-] (each is a pair per left-arm primitive in every tick's guard).
MAX_OBSTACLES = 64


@dataclass(frozen=True)
class SceneObstacle:
    """Attributes: primitive; expires_monotonic_s: ``time.monotonic()`` at which it lapses
    (inf: never) [s]; ttl_s as given (None: no limit) [s]."""

    primitive: Primitive
    ttl_s: float | None
    expires_monotonic_s: float

    def to_dict(self, now_s: float) -> dict:
        d = self.primitive.to_dict()
        if self.ttl_s is not None:
            d["ttl_s"] = self.ttl_s
            d["remaining_s"] = max(0.0, self.expires_monotonic_s - now_s)
        return d


class SceneError(ValueError):
    """A scene request that cannot be applied. Attributes: error, values."""

    def __init__(self, error: str, message: str, **values) -> None:
        self.error, self.message, self.values = error, message, values
        super().__init__(f"{error}: {message}")


def parse_obstacles(items: Iterable[dict], now_s: float | None = None) -> list[SceneObstacle]:
    """JSON obstacles (``name``, ``type`` and its fields, optional ``ttl_s``) -> obstacles;
    raises :class:`arm.collision.CollisionModelError` or :class:`SceneError` on bad input."""
    now_s = time.monotonic() if now_s is None else now_s
    out: list[SceneObstacle] = []
    seen: set[str] = set()
    for item in items:
        d = dict(item)
        ttl = d.pop("ttl_s", None)
        prim = primitive_from_dict(d)
        if prim.name in seen:
            raise SceneError("duplicate_obstacle", f"obstacle name {prim.name!r} appears twice", name=prim.name)
        seen.add(prim.name)
        out.append(SceneObstacle(prim, None if ttl is None else float(ttl),
                                 float("inf") if ttl is None else now_s + float(ttl)))
    return out


class Scene:
    """Args: on_change: called with the live primitives after every change (in the
    changing thread, or the expiry timer's)."""

    def __init__(self, on_change: Callable[[tuple[Primitive, ...]], None] | None = None) -> None:
        self._lock = threading.RLock()
        self._obstacles: dict[str, SceneObstacle] = {}
        self._on_change = on_change
        self._timer: threading.Timer | None = None
        self.version = 0  # increments with every change [-]

    # ------------------------------------------------------------------ changes
    def replace(self, obstacles: list[SceneObstacle]) -> None:
        self._check_size(len(obstacles))
        with self._lock:
            self._obstacles = {o.primitive.name: o for o in obstacles}
            self._changed("replace")

    def upsert(self, obstacles: list[SceneObstacle]) -> None:
        if not obstacles:
            return
        with self._lock:
            merged = {**self._obstacles, **{o.primitive.name: o for o in obstacles}}
            self._check_size(len(merged))
            self._obstacles = merged
            self._changed("upsert")

    def delete(self, name: str) -> bool:
        with self._lock:
            if self._obstacles.pop(name, None) is None:
                return False
            self._changed("delete")
            return True

    def close(self) -> None:
        with self._lock:
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None

    # ------------------------------------------------------------------ reads
    def live(self, now_s: float | None = None) -> list[SceneObstacle]:
        now_s = time.monotonic() if now_s is None else now_s
        with self._lock:
            return [o for o in self._obstacles.values() if o.expires_monotonic_s > now_s]

    def primitives(self, extra: Iterable[SceneObstacle] = ()) -> tuple[Primitive, ...]:
        """The live primitives, those of ``extra`` replacing any of the same name."""
        merged = {o.primitive.name: o.primitive for o in self.live()}
        merged.update({o.primitive.name: o.primitive for o in extra})
        return tuple(merged.values())

    def to_dict(self) -> dict:
        now = time.monotonic()
        return {"version": self.version, "frame": "pelvis", "obstacles": [o.to_dict(now) for o in self.live(now)]}

    # ------------------------------------------------------------------ internals
    def _check_size(self, n: int) -> None:
        if n > MAX_OBSTACLES:
            raise SceneError("too_many_obstacles", f"a scene holds at most {MAX_OBSTACLES} obstacles",
                             count=n, limit=MAX_OBSTACLES)

    def _changed(self, why: str) -> None:
        now = time.monotonic()
        self._obstacles = {k: o for k, o in self._obstacles.items() if o.expires_monotonic_s > now}
        self.version += 1
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        expiries = [o.expires_monotonic_s for o in self._obstacles.values() if o.expires_monotonic_s < float("inf")]
        if expiries:
            self._timer = threading.Timer(max(0.0, min(expiries) - now) + 1e-3, self._expire)
            self._timer.daemon = True
            self._timer.start()
        prims = tuple(o.primitive for o in self._obstacles.values())
        log.info("scene_changed", extra={"why": why, "version": self.version, "obstacles": [p.name for p in prims]})
        if self._on_change is not None:
            self._on_change(prims)

    def _expire(self) -> None:
        with self._lock:
            self._timer = None
            self._changed("expired")
