"""Reaching an existing Dask scheduler (``--scheduler``): the address checked before any work, and
a first contact that tells a scheduler from a closed port, a silent server or another protocol
within :data:`CONNECT_TIMEOUT_S`; and a cluster's shutdown without its workers' noise
(:func:`quiet_shutdown`).

Dask's own client waits 30 s for a closed port, and for ever for a server that accepts and never
answers; a service speaking another protocol sends bytes that its reader takes for a message
length (exabytes, a ``MemoryError``). A scheduler speaks first on a new connection (its
handshake: an 8-byte little-endian length, then that many bytes of msgpack frames), so reading
that much, with a deadline, before handing the address to Dask answers all three in seconds.
"""

from __future__ import annotations

import re
import socket
import time
from contextlib import contextmanager

from kittishape.errors import UserError

CONNECT_TIMEOUT_S = 5.0  # to connect, and for the scheduler's first message
MAX_HANDSHAKE_BYTES = 1 << 20  # a scheduler's handshake is a few hundred bytes
_ADDRESS = re.compile(r"(?:(?P<scheme>[a-z][a-z0-9+.-]*)://)?"
                      r"(?P<host>\[[0-9a-fA-F:.]+\]|[^:/\[\]\s]+):(?P<port>[0-9]{1,5})")


def parse_scheduler(address: str) -> tuple[str, str, int]:
    """``tcp://HOST:PORT`` (or ``HOST:PORT``, ``tls://HOST:PORT``) → (scheme, host, port);
    a :class:`UserError` for anything else, before any work."""
    m = _ADDRESS.fullmatch(str(address).strip())
    scheme = (m["scheme"] or "tcp") if m else ""
    if m is None or scheme not in ("tcp", "tls") or not 0 < int(m["port"]) < 65536:
        raise UserError(f"--scheduler {address!r}: expected tcp://HOST:PORT (a Dask "
                        "scheduler's address, e.g. tcp://head:8786)")
    return scheme, m["host"].strip("[]"), int(m["port"])


def check_scheduler(address: str, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """Connect to ``address`` and read a Dask scheduler's first message, within ``timeout`` s
    (a refused connection is retried until then: a scheduler may be starting); a one-line
    :class:`UserError` if nothing answers or what answers is not Dask. TLS addresses are
    only parsed (Dask's client checks them, with the same timeout)."""
    scheme, host, port = parse_scheduler(address)
    if scheme != "tcp":
        return
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        try:
            sock = socket.create_connection((host, port), timeout=max(left, 0.05))
            break
        except ConnectionRefusedError as e:
            if left <= 0.25:
                raise UserError(f"cannot reach the Dask scheduler at {address} within "
                                f"{timeout:g} s ({e.strerror})") from None
            time.sleep(0.25)
        except TimeoutError:
            raise UserError(f"cannot reach the Dask scheduler at {address} within "
                            f"{timeout:g} s (no connection)") from None
        except OSError as e:  # no such host, no route
            raise UserError(f"cannot reach the Dask scheduler at {address} "
                            f"({e.strerror or e})") from None
    with sock:
        head = _read_exactly(sock, 8, deadline, address, timeout)
        n = int.from_bytes(head, "little")
        if not 0 < n <= MAX_HANDSHAKE_BYTES or not _is_handshake(
                _read_exactly(sock, n, deadline, address, timeout)):
            raise UserError(f"{address} is not a Dask scheduler (it answered in another "
                            "protocol)")


def _read_exactly(sock: socket.socket, n: int, deadline: float, address: str,
                  timeout: float) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        left = deadline - time.monotonic()
        try:
            if left <= 0:
                raise TimeoutError
            sock.settimeout(left)
            chunk = sock.recv(n - len(buf))
        except TimeoutError:
            raise UserError(f"no answer from {address} within {timeout:g} s: is it a Dask "
                            "scheduler?") from None
        except OSError as e:
            raise UserError(f"{address} closed the connection ({e.strerror or e}): is it a "
                            "Dask scheduler?") from None
        if not chunk:
            raise UserError(f"{address} closed the connection without a Dask handshake: is "
                            "it a Dask scheduler?")
        buf += chunk
    return bytes(buf)


def _is_handshake(body: bytes) -> bool:
    """The frames of a Dask message whose first frame is a msgpack dict (the handshake)."""
    try:
        import msgpack
        from distributed.protocol.utils import unpack_frames

        frames = unpack_frames(body, partial=True)[0]
        return bool(frames) and isinstance(msgpack.loads(frames[0], raw=False), dict)
    except Exception:  # whatever another protocol's bytes make of the decoders
        return False


@contextmanager
def quiet_shutdown(client):
    """Dask's loggers at CRITICAL while a cluster shuts down: this process's and (``client``:
    a cluster of ours) its workers'."""
    import logging

    log = logging.getLogger("distributed")
    level = log.level
    log.setLevel(logging.CRITICAL)
    if client is not None:
        try:
            client.run(quiet_logs)
        except Exception:  # workers already gone: nothing left to say anything
            pass
    try:
        yield
    finally:
        log.setLevel(level)


def quiet_logs() -> None:
    """Dask's loggers at CRITICAL in this process (run on each worker before a shutdown)."""
    import logging

    logging.getLogger("distributed").setLevel(logging.CRITICAL)
