"""A small WebSocket client (RFC 6455) on the standard library, for the ROS suite to read
vlink's /ws/state as a browser would: the handshake, text frames in, pongs out. Debian's
python3 here has no WebSocket package installed, and the suite needs only this much.

Each text message is handed on with the monotonic and wall (Unix) time of its arrival.
"""
import base64
import json
import os
import socket
import struct
import threading
import time


class WsError(Exception):
    pass


class StateStream:
    """Reads a WebSocket on a thread of its own and keeps (arrival_unix, arrival_mono, doc)."""

    def __init__(self, host, port, path):
        self.sock = socket.create_connection((host, port), timeout=10)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((
            "GET %s HTTP/1.1\r\nHost: %s:%d\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            "Sec-WebSocket-Key: %s\r\nSec-WebSocket-Version: 13\r\n\r\n" % (path, host, port, key)
        ).encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise WsError("the server closed during the handshake: %r" % head)
            head += chunk
        head, self.buf = head.split(b"\r\n\r\n", 1)
        status = head.split(b"\r\n", 1)[0]
        if b" 101 " not in status + b" ":
            raise WsError("no upgrade: %r" % status)
        self.sock.settimeout(None)
        self.lock = threading.Lock()
        self.items = []
        self.closed = None
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _exact(self, n):
        while len(self.buf) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise WsError("the server closed the socket")
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def _send(self, opcode, payload=b""):
        mask = os.urandom(4)
        n = len(payload)
        if n < 126:
            head = struct.pack("!BB", 0x80 | opcode, 0x80 | n)
        elif n < 65536:
            head = struct.pack("!BBH", 0x80 | opcode, 0x80 | 126, n)
        else:
            head = struct.pack("!BBQ", 0x80 | opcode, 0x80 | 127, n)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self.sock.sendall(head + mask + masked)

    def _read(self):
        message = b""
        try:
            while True:
                b0, b1 = self._exact(2)
                opcode, n = b0 & 0x0F, b1 & 0x7F
                if n == 126:
                    n = struct.unpack("!H", self._exact(2))[0]
                elif n == 127:
                    n = struct.unpack("!Q", self._exact(8))[0]
                if b1 & 0x80:
                    raise WsError("a server frame was masked")
                payload = self._exact(n)
                if opcode == 0x9:
                    self._send(0xA, payload)
                elif opcode == 0x8:
                    self.closed = "closed by the server: %r" % payload[2:]
                    return
                elif opcode in (0x1, 0x0):
                    message += payload
                    if b0 & 0x80:
                        now_unix, now_mono = time.time(), time.monotonic()
                        doc = json.loads(message.decode())
                        message = b""
                        with self.lock:
                            self.items.append((now_unix, now_mono, doc))
                            del self.items[:-20000]
        except (OSError, WsError, ValueError) as e:
            self.closed = self.closed or str(e)

    def since(self, mono):
        with self.lock:
            return [it for it in self.items if it[1] >= mono]

    def close(self):
        try:
            self._send(0x8, struct.pack("!H", 1000))
        except OSError:
            pass
        try:
            self.sock.close()
        except OSError:
            pass
