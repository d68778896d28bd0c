"""``/scene``: the named obstacles the proximity guard and admission check."""

from typing import Annotated

from fastapi import APIRouter
from pydantic import Field

from arm.collision import CollisionModelError
from service.deps import Guards, Manager
from service.errors import NotFound, ServiceError
from service.scene import SceneError, parse_obstacles
from service.schemas import SceneBody, obstacle_dicts


def _scene_call(fn):
    try:
        return fn()
    except (CollisionModelError, SceneError) as exc:
        error = getattr(exc, "error", "malformed")
        raise ServiceError(error, str(exc), **getattr(exc, "values", {})) from exc


def get_scene(m: Manager):
    return m.scene.to_dict()


def put_scene(body: SceneBody, m: Manager):
    obstacles = _scene_call(lambda: parse_obstacles(obstacle_dicts(body.obstacles)))
    _scene_call(lambda: m.put_scene(obstacles))  # refused near the arm (409)
    return m.scene.to_dict()


def delete_obstacle(name: Annotated[str, Field(max_length=64)], m: Manager):
    if not m.scene.delete(name):
        raise NotFound("no_such_obstacle", f"the scene has no obstacle {name!r}", name=name)
    return m.scene.to_dict()


def build(guards: Guards) -> APIRouter:
    router = APIRouter(prefix="/scene", tags=["scene"])
    router.add_api_route("", get_scene, methods=["GET"], dependencies=guards.reader)
    router.add_api_route("", put_scene, methods=["PUT"], dependencies=guards.auth)
    router.add_api_route("/{name}", delete_obstacle, methods=["DELETE"], dependencies=guards.auth)
    return router
