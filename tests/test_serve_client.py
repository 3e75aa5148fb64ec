"""The HTTP layer between a robot and the action server: kept-alive connections, TCP_NODELAY on both ends, and
a client that survives the server closing an idle connection."""

from __future__ import annotations

import asyncio.base_events
import json
import socket
import threading

import pytest
from fastapi import FastAPI, Request

from xvla_jax.serving import client as _client
from xvla_jax.serving import server as _server


@pytest.fixture
def echo_app():
    app = FastAPI()

    @app.get("/health")
    def health():
        return {"ok": True}

    @app.post("/act")
    async def act(request: Request):
        payload = json.loads(await request.body())
        return {"action": [[float(payload["x"])]]}

    return app


def test_background_server_sets_tcp_nodelay_on_its_connections(echo_app, monkeypatch):
    # asyncio sets TCP_NODELAY on accepted sockets only when the listening socket says IPPROTO_TCP; without it a
    # kept-alive client waited for the 40-ms delayed ACK between a response's two segments (44 ms per /health)
    seen = []
    original = asyncio.base_events._set_nodelay

    def spy(sock):
        original(sock)
        seen.append(sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY))

    monkeypatch.setattr(asyncio.base_events, "_set_nodelay", spy)
    with _server.BackgroundServer(echo_app) as srv:
        assert _client.Client(srv.host, srv.port).health() == {"ok": True}
    assert seen and all(v != 0 for v in seen), seen


def test_requests_share_one_connection_per_thread(echo_app):
    with _server.BackgroundServer(echo_app) as srv:
        c = _client.Client(srv.host, srv.port)
        assert c.post_act({"x": 1.0})[0].tolist() == [[1.0]]
        conn = c._local.conn
        assert conn.sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
        local_port = conn.sock.getsockname()[1]
        for i in range(3):
            assert c.post_act({"x": float(i)})[0].tolist() == [[float(i)]]
            assert c.health() == {"ok": True}
        assert c._local.conn is conn and conn.sock.getsockname()[1] == local_port  # no reconnect

        other = {}

        def in_thread():
            c.health()
            other["conn"] = c._local.conn

        t = threading.Thread(target=in_thread)
        t.start()
        t.join()
        assert other["conn"] is not conn  # http.client connections are not shared across threads
        c.close()
        assert c._local.conn is None
        assert c.health() == {"ok": True}  # a new connection after close


class _OneRequestPerConnection:
    """A raw HTTP server that answers one request per connection and then closes it without saying so, the way
    a server ends an idle kept-alive connection; `answer=False`: closes without answering."""

    def __init__(self, answer: bool = True):
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.answer, self.connections = answer, 0
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self):
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.connections += 1
            with conn:
                data = b""
                while b"\r\n\r\n" not in data:
                    data += conn.recv(65536)
                head, _, rest = data.partition(b"\r\n\r\n")
                length = next(
                    (int(x.split(b":")[1]) for x in head.split(b"\r\n") if x.lower().startswith(b"content-length")), 0
                )
                while len(rest) < length:
                    rest += conn.recv(65536)
                if self.answer:
                    body = json.dumps({"action": [[float(self.connections)]]}).encode()
                    conn.sendall(
                        b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: %d\r\n\r\n%s"
                        % (len(body), body)
                    )

    def close(self):
        self.sock.close()


def test_a_connection_the_server_closed_is_replaced_and_the_request_sent_again():
    srv = _OneRequestPerConnection()
    try:
        c = _client.Client("127.0.0.1", srv.port, timeout=10)
        got = [c.post_act({"x": 0})[0].item() for _ in range(3)]
        assert got == [1.0, 2.0, 3.0] and srv.connections == 3  # each later request found its connection closed
    finally:
        srv.close()


def test_a_server_that_never_answers_is_an_error_not_a_retry_loop():
    srv = _OneRequestPerConnection(answer=False)
    try:
        c = _client.Client("127.0.0.1", srv.port, timeout=10)
        with pytest.raises(ConnectionError):  # RemoteDisconnected on a fresh connection: not retried
            c.post_act({"x": 0})
        assert srv.connections == 1
        with pytest.raises(ConnectionError):  # the second call: again one fresh connection, one try
            c.post_act({"x": 0})
        assert srv.connections == 2
    finally:
        srv.close()


def test_error_statuses_carry_the_servers_message(echo_app):
    with _server.BackgroundServer(echo_app) as srv:
        c = _client.Client(srv.host, srv.port)
        with pytest.raises(_client.ClientError) as e:
            c._request("/nowhere")
        assert e.value.status == 404 and "Not Found" in e.value.message
        assert c.health() == {"ok": True}  # the connection still serves after an error status
