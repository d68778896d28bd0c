"""The typed dependencies of the HTTP routers: the trial manager, its settings, and the
token guards (``Annotated[..., Depends(...)]``), read from the app's state that
:func:`service.api.create_app` sets once.

Authority (when tokens are configured; ``Authorization: Bearer <token>``, the scheme
case-insensitive as RFC 7235 says, parsed by FastAPI's ``HTTPBearer``, compared in
constant time): see :mod:`service.api`.
"""

import hmac
from dataclasses import dataclass, field
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.errors import Forbidden, Unauthorized
from service.settings import ServiceSettings, is_loopback
from service.trials import TrialManager


async def get_manager(request: Request) -> TrialManager:  # async: no thread-pool hop (/stop must not wait for one)
    return request.app.state.manager


async def get_settings(request: Request) -> ServiceSettings:
    return request.app.state.manager.settings


Manager = Annotated[TrialManager, Depends(get_manager)]
Settings = Annotated[ServiceSettings, Depends(get_settings)]

bearer = HTTPBearer(auto_error=False, description="the client or the operator token (see the endpoint)")
Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]


@dataclass(frozen=True)
class Tokens:
    """The configured tokens (None: not configured) and whether the service listens off loopback."""

    client: str | None
    operator: str | None
    off_loopback: bool

    @classmethod
    def from_settings(cls, settings: ServiceSettings) -> "Tokens":
        return cls(settings.secret("token"), settings.secret("operator_token"), not is_loopback(settings.host))


async def get_tokens(request: Request) -> Tokens:
    return request.app.state.tokens


TokensDep = Annotated[Tokens, Depends(get_tokens)]


def matches(credentials: HTTPAuthorizationCredentials | None, *tokens: str | None) -> bool:
    supplied = (credentials.credentials if credentials is not None else "").encode()
    # every configured token is compared (constant time each), whichever matches
    return any([hmac.compare_digest(supplied, t.encode()) for t in tokens if t is not None])


async def require_token(credentials: Credentials, tokens: TokensDep) -> None:
    """The client token (when tokens are configured)."""
    if tokens.client is not None and not matches(credentials, tokens.client):
        raise Unauthorized("unauthorized", "a valid bearer token is required")


async def require_operator(credentials: Credentials, tokens: TokensDep) -> None:
    """The operator token (when tokens are configured)."""
    if tokens.operator is None:  # only possible with no client token either (settings)
        return
    if not matches(credentials, tokens.operator):
        raise Forbidden("operator_token_required", "this endpoint needs the operator token")


async def require_any_token(credentials: Credentials, tokens: TokensDep) -> None:
    """The client or the operator token (when tokens are configured)."""
    if tokens.client is not None and not matches(credentials, tokens.client, tokens.operator):
        raise Unauthorized("unauthorized", "a valid bearer token is required")


async def require_reader(credentials: Credentials, tokens: TokensDep) -> None:
    """Off loopback the read endpoints need the client or the operator token."""
    if tokens.off_loopback and not matches(credentials, tokens.client, tokens.operator):
        raise Unauthorized("unauthorized", "a valid bearer token is required")


@dataclass(frozen=True)
class Guards:
    """The dependencies each kind of endpoint gets in this configuration: a guard only where
    a token is needed, so the OpenAPI schema says which endpoints ask for one (a bearer
    security requirement) in this configuration, and no more."""

    auth: list = field(default_factory=list)
    operator: list = field(default_factory=list)
    any_token: list = field(default_factory=list)
    reader: list = field(default_factory=list)

    @classmethod
    def for_tokens(cls, tokens: Tokens) -> "Guards":
        def guard(check, needed: bool) -> list:
            return [Depends(check)] if needed else []

        return cls(auth=guard(require_token, tokens.client is not None),
                   operator=guard(require_operator, tokens.operator is not None),
                   any_token=guard(require_any_token, tokens.client is not None),
                   reader=guard(require_reader, tokens.off_loopback))
