"""A gate in front of foxglove-sdk's WebSocket server that admits only allowed ``Origin``s.

A browser lets any web page open a WebSocket to 127.0.0.1 and sends the page's origin
in the handshake; the SDK (0.30) accepts any origin, so a page the operator visits could
read the rig's telemetry. The gate listens on the user's port, reads each handshake's
headers and answers ``403`` to an ``Origin`` not allowed (a handshake without one, from
a local tool rather than a page, passes), then splices the connection to the SDK's
server. That server listens on a free loopback port behind TLS with a certificate made
for this process alone, which only the gate trusts: a page that finds the port cannot
complete a handshake with it.
"""

from __future__ import annotations

import asyncio
import datetime
import ipaddress
import ssl
import sys
import threading
from collections.abc import Callable, Collection
from typing import IO

from ..errors import ConfigError, HilError

MAX_HEADER = 16384  # a handshake's headers; a longer one is dropped
HEADER_TIMEOUT_S = 5.0
FORBIDDEN = b"HTTP/1.1 403 Forbidden\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
HOST = "127.0.0.1"
_UNREAD = (asyncio.IncompleteReadError, asyncio.LimitOverrunError, asyncio.TimeoutError, OSError)


def throwaway_tls() -> tuple[bytes, bytes]:
    """A self-signed certificate for 127.0.0.1 and its PKCS#8 key, PEM, valid for a day."""
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import NameOID
    except ImportError:
        raise ConfigError(
            "--foxglove needs the cryptography package: pip install 'hil-spsdc[foxglove]'"
        ) from None
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "hil foxglove bridge")])
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address(HOST))]),
            critical=False,
        )
        .sign(key, hashes.SHA256())
    )
    key_pem = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    return cert.public_bytes(serialization.Encoding.PEM), key_pem


def origin_of(head: bytes) -> str | None:
    """The handshake's ``Origin`` header (the last one), or None."""
    origin = None
    for line in head.split(b"\r\n")[1:]:
        name, sep, value = line.partition(b":")
        if sep and name.strip().lower() == b"origin":
            origin = value.strip().decode("latin-1")
    return origin


class OriginGate:
    """Listens on ``HOST:port``; admits handshakes whose Origin is absent or in ``allowed``
    and splices them to the TLS server on ``upstream_port`` that ``cert`` identifies."""

    def __init__(
        self,
        port: int,
        upstream_port: int,
        cert: bytes,
        allowed: Collection[str],
        err: IO[str] | None = None,
    ) -> None:
        self.allowed = frozenset(allowed)
        self.upstream_port = upstream_port
        self.tls = ssl.create_default_context(cadata=cert.decode())
        self.err = err or sys.stderr
        self.refused = 0
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._failed: BaseException | None = None
        self._thread = threading.Thread(
            target=self._run, args=(port,), name="foxglove-origin-gate", daemon=True
        )
        self._thread.start()
        self._ready.wait()
        if self._failed is not None:
            raise HilError(f"--foxglove: cannot serve on {HOST}:{port}: {self._failed}")

    def _run(self, port: int) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._server = self._loop.run_until_complete(
                asyncio.start_server(self._handle, HOST, port, limit=MAX_HEADER)
            )
        except OSError as exc:
            self._failed = exc
            self._ready.set()
            return
        self.port = self._server.sockets[0].getsockname()[1]
        self._ready.set()
        self._loop.run_forever()

    def stop(self) -> None:
        if self._failed is not None:
            return

        def close() -> None:
            self._server.close()
            self._loop.stop()

        self._loop.call_soon_threadsafe(close)
        self._thread.join(5)

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), HEADER_TIMEOUT_S)
        except _UNREAD:  # closed, too long, or too slow: no handshake
            writer.close()
            return
        origin = origin_of(head)
        if origin is not None and origin not in self.allowed:
            self.refused += 1
            print(
                f"hil monitor: refused a WebSocket from Origin {origin} "
                f"(--allow-origin {origin} admits it)",
                file=self.err,
                flush=True,
            )
            writer.write(FORBIDDEN)
            await _close(writer)
            return
        try:
            up_reader, up_writer = await asyncio.open_connection(
                HOST, self.upstream_port, ssl=self.tls, server_hostname=HOST
            )
        except (OSError, ssl.SSLError):
            writer.close()
            return
        up_writer.write(head)
        await asyncio.gather(
            _pump(reader, up_writer), _pump(up_reader, writer), return_exceptions=True
        )


async def _pump(src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
    try:
        while data := await src.read(65536):
            dst.write(data)
            await dst.drain()
    finally:
        await _close(dst)


async def _close(writer: asyncio.StreamWriter) -> None:
    try:
        writer.close()
        await writer.wait_closed()
    except (OSError, ssl.SSLError):
        pass


def gated_server(
    start: Callable[..., object], port: int, allowed: Collection[str], **kwargs: object
) -> tuple[object, OriginGate]:
    """foxglove-sdk's server (``start`` is its ``start_server``) behind an :class:`OriginGate`
    on ``port``; the server listens on a free loopback port, wss:// only."""
    cert, key = throwaway_tls()
    try:
        server = start(host=HOST, port=0, tls_cert=cert, tls_key=key, **kwargs)
    except Exception as exc:  # the SDK raises its own error types
        raise HilError(f"--foxglove: cannot start the WebSocket server: {exc}") from None
    try:
        gate = OriginGate(port, server.port, cert, allowed)  # type: ignore[attr-defined]
    except HilError:
        server.stop()  # type: ignore[attr-defined]
        raise
    return server, gate
