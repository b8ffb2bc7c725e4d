"""Optional bearer-token authentication of the /v1 endpoints (health and metrics stay open).

Off when ``BUCKETFILL_AUTH_TOKENS`` is empty. A missing or malformed ``Authorization: Bearer``
header gets 401, a token that is not one of the configured ones 403. Tokens are compared in
constant time against every configured token (no early exit that would leak which one is close).
"""

from __future__ import annotations

import hmac

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from bucketfill.service.errors import ApiError

bearer = HTTPBearer(auto_error=False, description="A token from BUCKETFILL_AUTH_TOKENS.")


def token_accepted(token: str, tokens: list[str]) -> bool:
    """True when ``token`` equals one of ``tokens``; time independent of where they differ."""
    given = token.encode()
    ok = False
    for candidate in tokens:
        ok |= hmac.compare_digest(given, candidate.encode())
    return ok


async def require_token(
    request: Request,
    credentials: HTTPAuthorizationCredentials | None = Depends(bearer),  # noqa: B008
) -> None:
    """FastAPI dependency: pass when auth is off or the bearer token is accepted."""
    tokens: list[str] = request.app.state.settings.auth_tokens
    if not tokens:
        return
    challenge = {"WWW-Authenticate": 'Bearer realm="bucketfill"'}
    if credentials is None or not credentials.credentials:
        raise ApiError(
            401,
            "unauthorized",
            "authentication is on: send 'Authorization: Bearer <token>'",
            "Authorization",
            challenge,
        )
    if not token_accepted(credentials.credentials, tokens):
        raise ApiError(
            403,
            "forbidden",
            "the bearer token is not accepted",
            "Authorization",
            {"WWW-Authenticate": 'Bearer realm="bucketfill", error="invalid_token"'},
        )
