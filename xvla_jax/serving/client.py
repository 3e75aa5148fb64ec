"""A light client for the X-VLA `POST /act` protocol: numpy + the standard library only (copy it anywhere).

    client = Client("127.0.0.1", 8010)
    actions = client.act([agentview, wrist], "put the bowl on the plate", proprio, domain_id=3)   # [30, 20]
    chunks, _ = client.post_act_batch([payload_a, payload_b])      # the batched form: one chunk per payload

`act_payload` builds the request exactly as the original LIBERO client (`evaluation/libero/libero_client.py:
ClientModel._format_query`) does: every array field is a json-numpy *string* (`json_numpy.dumps(arr)`), the
rest plain JSON. Imports nothing from xvla_jax, so the wire format is re-implemented here (10 lines).

Requests go over one kept-alive HTTP/1.1 connection per thread (the original client opens one per request:
a TCP handshake, and on the server an accept, each time), with `TCP_NODELAY`; a connection the server has closed
while idle (uvicorn after 5 s) is replaced and the request sent once more.
"""

from __future__ import annotations

import base64
import http.client
import json
import socket
import threading
from collections.abc import Sequence
from typing import Any

import numpy as np


class ClientError(RuntimeError):
    """The server answered with an error status; `status` and the server's `message`."""

    def __init__(self, status: int, message: str):
        super().__init__(f"HTTP {status}: {message}")
        self.status, self.message = status, message


def dumps_array(a: np.ndarray) -> str:
    """`json_numpy.dumps(a)`: {"__numpy__": base64 of the C-order bytes, "dtype": numpy descr, "shape": [...]}."""
    a = np.asarray(a)
    descr = np.lib.format.dtype_to_descr(a.dtype)
    data = base64.b64encode(np.ascontiguousarray(a).tobytes()).decode()
    return json.dumps({"__numpy__": data, "dtype": descr, "shape": list(a.shape)})


def act_payload(
    images: Sequence[np.ndarray | bytes], instruction: str, proprio: np.ndarray, domain_id: int, steps: int = 10
) -> dict[str, Any]:
    """The `/act` JSON body: `image0..` (uint8 HWC RGB arrays or encoded PNG/JPEG bytes), proprio, instruction."""
    if not 1 <= len(images) <= 3:
        raise ValueError(f"X-VLA takes 1 to 3 images (image0..image2), got {len(images)}")
    payload: dict[str, Any] = {"proprio": dumps_array(np.asarray(proprio)), "language_instruction": instruction}
    for i, img in enumerate(images):
        arr = np.frombuffer(img, np.uint8) if isinstance(img, (bytes, bytearray)) else np.asarray(img)
        payload[f"image{i}"] = dumps_array(arr)
    payload["domain_id"] = int(domain_id)
    payload["steps"] = int(steps)
    return payload


class Client:
    """HTTP client of one action server."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8010, *, timeout: float = 60.0):
        self.host, self.port = host, int(port)
        self.base = f"http://{host}:{port}"
        self.timeout = timeout
        self._local = threading.local()  # one connection per thread: an HTTPConnection serves one request at a time

    def close(self) -> None:
        """Close this thread's connection (the next request opens a new one)."""
        conn = getattr(self._local, "conn", None)
        self._local.conn = None
        if conn is not None:
            conn.close()

    def _connection(self) -> http.client.HTTPConnection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout)
            conn.connect()
            # a request's headers and body leave at once, not after the server's delayed ACK of the first segment
            conn.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._local.conn = conn
        return conn

    def _request(self, path: str, body: bytes | None = None) -> tuple[Any, dict[str, str]]:
        method = "POST" if body is not None else "GET"
        headers = {"Content-Type": "application/json"} if body is not None else {}
        for attempt in range(2):
            reused = getattr(self._local, "conn", None) is not None
            conn = self._connection()
            try:
                conn.request(method, path, body=body, headers=headers)
                resp = conn.getresponse()
                raw = resp.read()
            except (http.client.RemoteDisconnected, BrokenPipeError, ConnectionResetError):
                self.close()
                if reused and attempt == 0:
                    continue  # the server closed the idle connection before this request reached it
                raise
            except BaseException:
                self.close()  # a timeout or an interrupt leaves the connection mid-response
                raise
            if resp.will_close:
                self.close()
            break
        response_headers = {k.lower(): v for k, v in resp.getheaders()}
        if resp.status >= 400:
            try:
                msg = json.loads(raw).get("error", raw.decode(errors="replace"))
            except (ValueError, AttributeError):
                msg = raw.decode(errors="replace")
            raise ClientError(resp.status, msg)
        return json.loads(raw), response_headers

    def post_act(self, payload: dict[str, Any]) -> tuple[np.ndarray, dict[str, str]]:
        """POST a ready payload → (actions [t, a], response headers with lower-case names)."""
        data, headers = self._request("/act", json.dumps(payload).encode())
        return np.asarray(data["action"], dtype=np.float32), headers

    def post_act_body(self, body: bytes) -> tuple[np.ndarray, dict[str, str]]:
        """POST an already JSON-encoded `/act` body (encode once, send many: benchmarks, replay)."""
        data, headers = self._request("/act", body)
        return np.asarray(data["action"], dtype=np.float32), headers

    def post_act_batch(self, payloads: Sequence[dict[str, Any]]) -> tuple[list[np.ndarray], dict[str, str]]:
        """POST several payloads as one batched request (a JSON array) → (actions per payload, headers)."""
        data, headers = self._request("/act", json.dumps(list(payloads)).encode())
        return [np.asarray(a, dtype=np.float32) for a in data["actions"]], headers

    def act(
        self,
        images: Sequence[np.ndarray | bytes],
        instruction: str,
        proprio: np.ndarray,
        domain_id: int,
        steps: int = 10,
        seed: int | None = None,
    ) -> np.ndarray:
        """Actions `[chunk_len, action_dim]` for one observation (`seed`: fixed noise, a server addition)."""
        payload = act_payload(images, instruction, proprio, domain_id, steps)
        if seed is not None:
            payload["seed"] = int(seed)
        return self.post_act(payload)[0]

    def health(self) -> dict[str, Any]:
        return self._request("/health")[0]

    def metadata(self) -> dict[str, Any]:
        return self._request("/metadata")[0]
