"""Framed messages over a socket: size limit and deadline per message, ERROR and close.

Both ends use :class:`MessageStream`; :func:`error_reply` says which ERROR answers a failure.
"""

from __future__ import annotations

import contextlib
import socket
import time

from rgdagger.collect.bridge.messages import ErrorMsg
from rgdagger.collect.bridge.protocol import (
    DEFAULT_MAX_MESSAGE_BYTES,
    LENGTH_BYTES,
    BridgeError,
    BridgeTimeout,
    Message,
    MsgType,
    PeerClosed,
    ProtocolError,
    RemoteError,
    decode_body,
    encode_message,
    read_length,
)

DEFAULT_HOST = "127.0.0.1"
"""The server binds to loopback unless told otherwise (the protocol has no authentication)."""
DEFAULT_PORT = 7447
"""Port of the command-line server and client."""
DEFAULT_TIMEOUT_S = 30.0
"""Server: seconds one client message may take to arrive (from when it is awaited)."""
DEFAULT_CLIENT_TIMEOUT_S = 120.0
"""Client: the toolkit may load a novice or open a log before it answers."""
LINGER_S = 0.5
"""After an ERROR reply, how long the closing side drains the peer's unread bytes (so the
reply is not lost to a TCP reset)."""


class MessageStream:
    """Framed messages over one connected socket, with a size limit and a deadline per
    message (a client trickling bytes cannot hold a read past ``timeout_s``)."""

    def __init__(
        self,
        sock: socket.socket,
        *,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        timeout_s: float | None = DEFAULT_TIMEOUT_S,
        peer: str = "peer",
    ) -> None:
        self.sock = sock
        self.max_message_bytes = int(max_message_bytes)
        self.timeout_s = timeout_s
        self.peer = peer
        self.closed = False
        if sock.family in (socket.AF_INET, socket.AF_INET6):  # one small message per step
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def send(self, msg: Message) -> None:
        """Send one message (BridgeTimeout / PeerClosed when the socket fails)."""
        data = encode_message(msg.type, msg.header, msg.payload)
        self.sock.settimeout(self.timeout_s)
        try:
            self.sock.sendall(data)
        except TimeoutError:
            raise BridgeTimeout(f"{self.peer}: sending {msg.type.name} timed out") from None
        except OSError as exc:
            raise PeerClosed(
                f"{self.peer}: connection lost sending {msg.type.name}: {exc}"
            ) from None

    def recv(self) -> Message:
        """The next message; an ERROR from the peer is raised as :class:`RemoteError`."""
        deadline = None if not self.timeout_s else time.monotonic() + self.timeout_s
        n = read_length(self._read(LENGTH_BYTES, deadline, first=True), self.max_message_bytes)
        msg = decode_body(self._read(n, deadline))
        if msg.type == MsgType.ERROR:
            raise ErrorMsg.from_message(msg).exception()
        return msg

    def _read(self, n: int, deadline: float | None, first: bool = False) -> memoryview:
        buf = memoryview(bytearray(n))
        got = 0
        while got < n:
            if deadline is not None:
                left = deadline - time.monotonic()
                if left <= 0.0:
                    raise self._late()
                self.sock.settimeout(left)
            try:
                k = self.sock.recv_into(buf[got:])
            except TimeoutError:
                raise self._late() from None
            except OSError as exc:
                raise PeerClosed(f"{self.peer}: connection lost: {exc}") from None
            if k == 0:
                if first and got == 0:
                    raise PeerClosed(f"{self.peer} closed the connection")
                raise ProtocolError(
                    "bad_length", f"{self.peer}: the stream ended inside a message ({got}/{n})"
                )
            got += k
        return buf

    def _late(self) -> BridgeTimeout:
        return BridgeTimeout(f"{self.peer}: no complete message within {self.timeout_s} s")

    def fail(self, code: str, message: str) -> None:
        """Reply ERROR (best effort) and close, draining the peer's unread bytes briefly."""
        if self.closed:
            return
        with contextlib.suppress(BridgeError):
            self.send(ErrorMsg(code, message).to_message())
        self.close(linger=True)

    def close(self, linger: bool = False) -> None:
        """Close the socket (``linger``: half-close first and drain for up to LINGER_S)."""
        if self.closed:
            return
        self.closed = True
        if linger:
            try:
                self.sock.shutdown(socket.SHUT_WR)
                end = time.monotonic() + LINGER_S
                drained = 0
                while drained < 4 * self.max_message_bytes:
                    left = end - time.monotonic()
                    if left <= 0:
                        break
                    self.sock.settimeout(left)
                    chunk = self.sock.recv(65536)
                    if not chunk:
                        break
                    drained += len(chunk)
            except OSError:
                pass
        self.sock.close()


def error_reply(exc: BaseException) -> tuple[str, str] | None:
    """The ERROR to send for ``exc`` (None: the peer is gone or sent the error itself)."""
    if isinstance(exc, (PeerClosed, RemoteError)):
        return None
    if isinstance(exc, BridgeError):
        return exc.code, str(exc)
    return "internal", f"the toolkit failed: {type(exc).__name__}: {exc}"
