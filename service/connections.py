"""HTTP connections of ``tadp serve``: uvicorn's h11 protocol with the waits on a client bounded.

- **Headers**: a request's line and headers must arrive within ``header_timeout_s`` of the connection's start or
  of the previous response. Past it a connection that sent part of a request gets 408 and is closed; one that
  sent nothing is closed (``errors{cause="header_timeout"}``). uvicorn and h11 bound the headers' size
  (``h11_max_incomplete_event_size``), not their time.
- **Shutdown**: at SIGTERM uvicorn lets every request in progress finish, a trickling upload included. Here a
  request whose body is still arriving gets 503 (``Connection: close``) and is cut off at once
  (``errors{cause="shutdown"}``); inference already running still finishes within ``graceful_shutdown_s``.

Bodies have their own deadlines in the app (:mod:`tadp.service.uploads`), so the Ray service, which runs the same
app behind Ray Serve's proxy, has those too."""

from __future__ import annotations

from typing import Callable

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from .errors import SHUTDOWN_SCOPE_KEY

__all__ = ["bounded_protocol", "BoundedH11Protocol"]


def _answer(conn: h11.Connection, transport, status: int, reason: bytes, code: str, message: str) -> None:
    """Write a JSON error with ``Connection: close`` straight on the connection (the app is not asked)."""
    body = b'{"error": {"code": "%s", "message": "%s"}}' % (code.encode(), message.encode())
    try:
        transport.write(conn.send(h11.Response(status_code=status, reason=reason, headers=[
            (b"content-type", b"application/json"), (b"connection", b"close"),
            (b"content-length", str(len(body)).encode())])))
        transport.write(conn.send(h11.Data(data=body)) + conn.send(h11.EndOfMessage()))
    except h11.LocalProtocolError:
        pass


class BoundedH11Protocol(H11Protocol):
    """:class:`H11Protocol` with a header deadline and uploads cut at shutdown (the module docstring)."""

    header_timeout_s: float = 10.0
    on_header_timeout: Callable[[], None] = staticmethod(lambda: None)
    on_shutdown_cut: Callable[[], None] = staticmethod(lambda: None)

    def connection_made(self, transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._head_timer = None
        self._cycle_seen = None
        self._arm_head_timer()

    def _arm_head_timer(self) -> None:
        self._cancel_head_timer()
        self._head_bytes = 0
        self._head_timer = self.loop.call_later(self.header_timeout_s, self._head_timeout)

    def _cancel_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _note_new_request(self) -> None:
        """A new request head was parsed (uvicorn made a new cycle for it): its headers are in time."""
        if self.cycle is not None and self.cycle is not self._cycle_seen:
            self._cycle_seen = self.cycle
            self._cancel_head_timer()

    def data_received(self, data: bytes) -> None:
        self._head_bytes += len(data)
        super().data_received(data)
        self._note_new_request()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            self._note_new_request()  # a pipelined request parsed just now
            if self.cycle is None or self.cycle.response_complete:
                self._arm_head_timer()  # the next request's headers are due in time too

    def connection_lost(self, exc) -> None:
        self._cancel_head_timer()
        super().connection_lost(exc)

    def _head_timeout(self) -> None:
        self._head_timer = None
        if self.transport.is_closing() or (self.cycle is not None and not self.cycle.response_complete):
            return
        self.on_header_timeout()
        if self._head_bytes and self.conn.our_state is h11.IDLE:
            _answer(self.conn, self.transport, 408, b"Request Timeout", "header_timeout",
                    "the request headers did not arrive in time")
        self.transport.close()

    def shutdown(self) -> None:
        cycle = self.cycle
        if cycle is not None and not cycle.response_started and cycle.more_body and not cycle.disconnected:
            self.on_shutdown_cut()
            _answer(self.conn, self.transport, 503, b"Service Unavailable", "shutting_down",
                    "the server is shutting down")
            cycle.scope[SHUTDOWN_SCOPE_KEY] = True  # type: ignore[literal-required]
            cycle.disconnected = True  # the app's own answer is not sent
            cycle.message_event.set()  # the app's pending receive() returns http.disconnect
            self._cancel_head_timer()
            self.transport.close()
            return
        super().shutdown()


def bounded_protocol(header_timeout_s: float, on_header_timeout: Callable[[], None],
                     on_shutdown_cut: Callable[[], None]) -> type[BoundedH11Protocol]:
    """The protocol class to give ``uvicorn.run(http=...)``, with these bounds and metric callbacks."""
    return type("TadpH11Protocol", (BoundedH11Protocol,), {
        "header_timeout_s": header_timeout_s, "on_header_timeout": staticmethod(on_header_timeout),
        "on_shutdown_cut": staticmethod(on_shutdown_cut)})
