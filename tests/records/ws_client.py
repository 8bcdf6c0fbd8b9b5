"""A minimal Foxglove WebSocket client for the tests (RFC 6455 over a plain socket, no
dependency): handshake with the Foxglove subprotocols, JSON ops, binary messageData.

Only what the tests need: text and binary frames from the server (unmasked, maybe
fragmented), masked text frames to it (subscribe), ping answered, close ends it.
"""
from __future__ import annotations

import base64
import json
import os
import socket
import struct
from urllib.parse import urlparse

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
OP_MESSAGE_DATA = 1


class Closed(Exception):
    pass


class FoxgloveClient:
    def __init__(self, url: str, timeout: float):
        u = urlparse(url)
        assert u.scheme == "ws", url
        self.sock = socket.create_connection((u.hostname, u.port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((
            f"GET {u.path or '/'} HTTP/1.1\r\nHost: {u.hostname}:{u.port}\r\n"
            "Upgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
            f"Sec-WebSocket-Protocol: {', '.join(SUBPROTOCOLS)}\r\n\r\n").encode())
        self.f = self.sock.makefile("rb")
        status = self.f.readline()
        headers = {}
        while True:
            line = self.f.readline()
            if line in (b"\r\n", b""):
                break
            k, _, v = line.decode().partition(":")
            headers[k.strip().lower()] = v.strip()
        if b" 101 " not in status:
            raise AssertionError(f"handshake refused: {status!r} {headers}")
        self.subprotocol = headers.get("sec-websocket-protocol")

    def _read(self, n: int) -> bytes:
        b = self.f.read(n)
        if len(b) < n:
            raise Closed("connection closed")
        return b

    def _frame(self) -> tuple[bool, int, bytes]:
        b0, b1 = self._read(2)
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack(">H", self._read(2))[0]
        elif n == 127:
            n = struct.unpack(">Q", self._read(8))[0]
        mask = self._read(4) if b1 & 0x80 else None
        data = self._read(n)
        if mask:
            data = bytes(c ^ mask[i % 4] for i, c in enumerate(data))
        return bool(b0 & 0x80), b0 & 0x0F, data

    def _send(self, opcode: int, data: bytes) -> None:
        mask = os.urandom(4)
        n = len(data)
        hdr = bytes([0x80 | opcode])
        if n < 126:
            hdr += bytes([0x80 | n])
        elif n < 1 << 16:
            hdr += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            hdr += bytes([0x80 | 127]) + struct.pack(">Q", n)
        self.sock.sendall(hdr + mask + bytes(c ^ mask[i % 4] for i, c in enumerate(data)))

    def recv(self):
        """The next message: a dict (a JSON op) or (subscription id, log time ns, payload)."""
        parts, first = [], None
        while True:
            fin, op, data = self._frame()
            if op == 0x8:
                raise Closed("server closed")
            if op == 0x9:
                self._send(0xA, data)
                continue
            if op == 0xA:
                continue
            if op in (1, 2):
                first = op
            parts.append(data)
            if fin:
                break
        data = b"".join(parts)
        if first == 1:
            return json.loads(data)
        assert data[0] == OP_MESSAGE_DATA, data[:1]
        sub, ns = struct.unpack_from("<IQ", data, 1)
        return sub, ns, data[13:]

    def send_json(self, obj) -> None:
        self._send(0x1, json.dumps(obj).encode())

    def close(self) -> None:
        try:
            self._send(0x8, struct.pack(">H", 1000))
        except OSError:
            pass
        self.sock.close()
