"""The one token check of every protocol: the API bearer token (HTTP `Authorization`, gRPC `authorization`
metadata) and the shared-memory token (HTTP `Plans-Shm-Token`, gRPC `plans-shm-token`), compared in constant time."""

from __future__ import annotations

import hmac

from pydantic import SecretStr

from service.errors import ApiError

SHM_TOKEN_HEADER = "Plans-Shm-Token"  # gRPC metadata keys are lower case: plans-shm-token
BEARER_CHALLENGE = {"WWW-Authenticate": "Bearer"}


def matches(given: str, token: SecretStr) -> bool:
    return hmac.compare_digest(given.encode(), token.get_secret_value().encode())


def check_bearer(token: SecretStr | None, authorization: str | None, field: str = "Authorization") -> None:
    """401 unless `authorization` is `Bearer <token>`; nothing to check without a token."""
    if token is None:
        return
    scheme, _, given = (authorization or "").partition(" ")
    if scheme.lower() != "bearer" or not matches(given.strip(), token):
        message = f"{field}: missing or wrong bearer token (send `{field}: Bearer <token>`)"
        raise ApiError(401, message, BEARER_CHALLENGE)


def check_shm_token(token: SecretStr | None, given: str | None, field: str = SHM_TOKEN_HEADER) -> None:
    """401 unless `given` is the shared-memory token (PLANS_SHM_TOKEN); nothing to check without one."""
    if token is not None and not matches(given or "", token):
        raise ApiError(401, f"{field}: missing or wrong shared-memory token (PLANS_SHM_TOKEN)")
