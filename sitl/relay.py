"""A TCP relay to cut real links: the Zenoh sessions of two daemons talk through it.

``TcpRelay(target_port)`` listens on an ephemeral loopback port and forwards every connection
to ``target_port``. :meth:`TcpRelay.cut` closes every forwarded connection and refuses new ones
(the peers see their link die, as a radio out of range); :meth:`TcpRelay.restore` accepts again,
and the sessions' connect retries find their way back. Used by the real-process partition
test (tests/onboard/test_onboard_partition.py) on the schedule of a :class:`sitl.links.LinkPlan`.
"""

from __future__ import annotations

import contextlib
import selectors
import socket
import threading


class TcpRelay:
    def __init__(self, target_port: int, host: str = "127.0.0.1") -> None:
        self.target = (host, target_port)
        self._srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind((host, 0))
        self._srv.listen(16)
        self._srv.setblocking(False)
        self.port: int = self._srv.getsockname()[1]
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._srv, selectors.EVENT_READ, None)
        self._pairs: dict[socket.socket, socket.socket] = {}
        self._lock = threading.Lock()
        self._open = True
        self._stop = False
        self.connections = 0  # accepted while open, for the test's own checks
        self._thread = threading.Thread(target=self._run, name=f"relay-{self.port}", daemon=True)
        self._thread.start()

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def cut(self) -> None:
        """Drop every connection and refuse new ones until :meth:`restore`."""
        with self._lock:
            self._open = False
            for s in list(self._pairs):
                self._close(s)

    def restore(self) -> None:
        with self._lock:
            self._open = True

    def close(self) -> None:
        self._stop = True
        self._thread.join(timeout=5)
        with self._lock:
            for s in list(self._pairs):
                self._close(s)
        self._sel.close()
        self._srv.close()

    def _close(self, s: socket.socket) -> None:
        peer = self._pairs.pop(s, None)
        for x in (s, peer):
            if x is None:
                continue
            self._pairs.pop(x, None)
            with contextlib.suppress(KeyError, ValueError):
                self._sel.unregister(x)
            with contextlib.suppress(OSError):
                x.close()

    def _run(self) -> None:
        while not self._stop:
            for key, _ in self._sel.select(timeout=0.1):
                with self._lock:
                    s = key.fileobj
                    if s is self._srv:
                        self._accept()
                    elif s in self._pairs:
                        self._pump(s)

    def _accept(self) -> None:
        try:
            c, _ = self._srv.accept()
        except OSError:
            return
        if not self._open:
            c.close()  # refused: the peer's connect retries until the relay is restored
            return
        try:
            up = socket.create_connection(self.target, timeout=1.0)
        except OSError:
            c.close()
            return
        for x in (c, up):
            x.settimeout(2.0)
            x.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._sel.register(x, selectors.EVENT_READ, None)
        self._pairs[c], self._pairs[up] = up, c
        self.connections += 1

    def _pump(self, s: socket.socket) -> None:
        try:
            data = s.recv(65536)  # readable: does not block
        except OSError:
            data = b""
        if not data:
            self._close(s)
            return
        try:
            self._pairs[s].sendall(data)  # blocking with a timeout: never a torn Zenoh frame
        except OSError:
            self._close(s)
