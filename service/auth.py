"""Optional API-key authentication for HTTP and gRPC (setting ``api_key``; off when unset).

A caller sends the key as ``Authorization: Bearer KEY`` or ``x-api-key: KEY``
(HTTP headers or gRPC metadata). Keys are compared with
:func:`hmac.compare_digest` so that the time taken does not reveal how much of
a guess was right. Liveness and readiness probes (``/healthz``, ``/readyz``,
``grpc.health.v1``) stay open: an orchestrator must be able to probe without a
secret, and they reveal nothing.
"""

from __future__ import annotations

import hmac
from collections.abc import Awaitable, Callable, Iterable
from typing import Any

import grpc
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Receive, Scope, Send

from service.metrics import Metrics

OPEN_HTTP_PATHS = frozenset({"/healthz", "/readyz"})
OPEN_GRPC_PREFIXES = ("/grpc.health.v1.Health/",)
UNAUTHORIZED = "unauthorized"


def key_matches(presented: str | bytes | None, key: bytes) -> bool:
    """Constant-time comparison of a presented key with the configured one."""
    if presented is None:
        return False
    if isinstance(presented, str):
        try:
            presented = presented.encode("utf-8")
        except UnicodeEncodeError:
            return False
    return hmac.compare_digest(presented, key)


def presented_key(items: Iterable[tuple[str, Any]]) -> str | bytes | None:
    """The key from ``authorization: Bearer KEY`` or ``x-api-key: KEY`` (names lower-case)."""
    for name, value in items:
        if name == "x-api-key":
            return value  # type: ignore[no-any-return]
        if name == "authorization":
            text = value.decode("latin-1") if isinstance(value, bytes) else str(value)
            scheme, _, token = text.partition(" ")
            if scheme.lower() == "bearer":
                return token.strip()
    return None


class ApiKeyMiddleware:
    """Pure ASGI: a request without the right key gets 401 before any route (or body read) runs."""

    def __init__(self, app: ASGIApp, api_key: str, metrics: Metrics) -> None:
        self.app = app
        self.key = api_key.encode("utf-8")
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("path") in OPEN_HTTP_PATHS:
            await self.app(scope, receive, send)
            return
        headers = [(k.decode("latin-1").lower(), v) for k, v in scope["headers"]]
        if key_matches(presented_key(headers), self.key):
            await self.app(scope, receive, send)
            return
        self.metrics.rejected.labels(UNAUTHORIZED).inc()
        body = {"error": {"code": UNAUTHORIZED, "message": "missing or wrong API key (send Authorization: Bearer KEY)"}}
        resp = JSONResponse(body, status_code=401, headers={"WWW-Authenticate": "Bearer"})
        await resp(scope, receive, send)


class ApiKeyInterceptor(grpc.aio.ServerInterceptor):
    """Ends every call without the right key in its metadata with ``UNAUTHENTICATED`` (health checks excepted)."""

    def __init__(self, api_key: str, metrics: Metrics) -> None:
        self.key = api_key.encode("utf-8")
        self.metrics = metrics

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        method = handler_call_details.method or ""
        if method.startswith(OPEN_GRPC_PREFIXES):
            return await continuation(handler_call_details)
        metadata = handler_call_details.invocation_metadata or ()
        if key_matches(presented_key((m.key, m.value) for m in metadata), self.key):
            return await continuation(handler_call_details)
        self.metrics.rejected.labels(UNAUTHORIZED).inc()
        handler = await continuation(handler_call_details)
        return _refusing(handler)


def _refusing(handler: grpc.RpcMethodHandler | None) -> grpc.RpcMethodHandler:
    """A handler of the same streaming shape as ``handler`` that aborts at once, before reading a message."""
    message = "missing or wrong API key (send metadata authorization: Bearer KEY)"

    async def unary(request: Any, context: grpc.aio.ServicerContext) -> Any:
        await context.abort(grpc.StatusCode.UNAUTHENTICATED, message)

    async def streaming(request: Any, context: grpc.aio.ServicerContext) -> Any:
        await context.abort(grpc.StatusCode.UNAUTHENTICATED, message)
        yield  # pragma: no cover  (makes this an async generator, as a streaming handler must be)

    req_stream = bool(handler and handler.request_streaming)
    resp_stream = bool(handler and handler.response_streaming)
    # No deserializer: the (possibly large) request is never parsed for a caller who is refused.
    if req_stream and resp_stream:
        return grpc.stream_stream_rpc_method_handler(streaming)
    if req_stream:
        return grpc.stream_unary_rpc_method_handler(unary)
    if resp_stream:
        return grpc.unary_stream_rpc_method_handler(streaming)
    return grpc.unary_unary_rpc_method_handler(unary)
