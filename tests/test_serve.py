"""Action server: the original X-VLA `/act` protocol end to end over loopback HTTP, and malformed requests."""

from __future__ import annotations

import base64
import concurrent.futures
import io
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np
import pytest
from PIL import Image

from xvla_jax import serve
from xvla_jax.serving import batching as _batching
from xvla_jax.serving import client as _client
from xvla_jax.serving import json_numpy as _jn
from xvla_jax.serving import server as _server


def json_numpy_dumps(o: np.ndarray) -> str:
    """`json_numpy.dumps` (package v2.1, `default`): the bytes the original clients send."""
    data = o.data if o.flags["C_CONTIGUOUS"] else o.tobytes()
    return json.dumps(
        {"__numpy__": base64.b64encode(data).decode(), "dtype": np.lib.format.dtype_to_descr(o.dtype), "shape": o.shape}
    )


def libero_query(obs: dict, goal: str) -> dict:
    """`evaluation/libero/libero_client.py: ClientModel._format_query`, first call (proprio from the robot)."""
    main_view = np.flip(np.flip(obs["agentview_image"], 0), 1)
    wrist_view = obs["robot0_eye_in_hand_image"]
    proprio = np.concatenate([obs["robo_pos"], obs["robo_ori"], np.array([0.0])], axis=-1)
    proprio = np.concatenate([proprio, np.zeros_like(proprio)], axis=-1)
    return {
        "proprio": json_numpy_dumps(proprio),
        "language_instruction": goal,
        "image0": json_numpy_dumps(main_view),
        "image1": json_numpy_dumps(wrist_view),
        "domain_id": 3,
        "steps": 10,
    }


def libero_obs(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "agentview_image": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
        "robot0_eye_in_hand_image": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
        "robo_pos": rng.normal(size=3),
        "robo_ori": np.array([1.0, 0, 0, 0, 1, 0]),
    }


@pytest.fixture(scope="module")
def server(tiny_policy):
    app = _server.create_app(tiny_policy)
    with _server.BackgroundServer(app) as s:
        yield s


def _post(url: str, body: bytes) -> tuple[int, dict]:
    req = urllib.request.Request(url + "/act", data=body, method="POST", headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def test_json_numpy_wire_format_matches_package():
    for a in (
        np.arange(12, dtype=np.uint8).reshape(2, 2, 3),
        np.linspace(0, 1, 20),
        np.array(2.5, np.float32),
        np.arange(6, dtype=">i4").reshape(3, 2).T,
    ):
        s = json_numpy_dumps(a)
        assert json.loads(_client.dumps_array(a)) == json.loads(s)
        assert json.loads(_jn.dumps(a)) == json.loads(s)
        for form in (s, json.loads(s)):
            b = _jn.decode(form, "x")
            assert b.dtype == a.dtype and b.shape == a.shape
            np.testing.assert_array_equal(b, a)
    np.testing.assert_array_equal(_jn.decode([[1, 2], [3, 4]], "x"), [[1, 2], [3, 4]])


def test_health_is_ok_and_metadata_lists_chunk_domains_and_step_range(server, tiny_policy):
    c = _client.Client(server.host, server.port)
    assert c.health() == {"status": "ok"}
    meta = c.metadata()
    assert meta["chunk_len"] == 30 and meta["action_dim"] == 20 and meta["num_params"] > 0
    assert meta["domains"]["libero"]["domain_id"] == 3
    assert meta["steps"] == {"default": 10, "min": 1, "max": 100}


def test_libero_client_request_gets_the_policys_chunk(server, tiny_policy):
    requests = pytest.importorskip("requests")
    obs, goal = libero_obs(0), "put the bowl on the plate"
    payload = libero_query(obs, goal)
    tiny_policy.reseed(11)
    resp = requests.post(server.url + "/act", json=payload, timeout=60)  # exactly the LIBERO client's call
    resp.raise_for_status()
    data = resp.json()
    assert list(data) == ["action"]
    action = np.array(data["action"])
    assert action.shape == (30, 20) and np.all(np.isfinite(action))
    assert "sample;dur=" in resp.headers["Server-Timing"]
    # the LIBERO client's post-processing runs on it
    assert action.ndim == 2 and action.shape[1] >= 10 and action[-1, :9].shape == (9,)
    # = the policy on the same inputs and noise stream
    tiny_policy.reseed(11)
    want = tiny_policy.predict(
        {
            "images": [np.flip(np.flip(obs["agentview_image"], 0), 1), obs["robot0_eye_in_hand_image"]],
            "instruction": goal,
            "domain": 3,
            "proprio": np.r_[obs["robo_pos"], obs["robo_ori"], 0.0, np.zeros(10)],
        }
    )
    np.testing.assert_allclose(action, want, atol=1e-6)


def _png(img: np.ndarray) -> np.ndarray:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return np.frombuffer(buf.getvalue(), np.uint8)


def test_png_bytes_and_arrays_give_the_same_chunk_and_bgr_decodes_like_cv2(server, tiny_policy):
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    base = {
        "proprio": json_numpy_dumps(np.zeros(20)),
        "language_instruction": "open the top drawer",
        "domain_id": "libero",
        "steps": 2,
    }
    c = _client.Client(server.host, server.port)
    tiny_policy.reseed(3)
    a_png, _ = c.post_act({**base, "image0": json_numpy_dumps(_png(img))})
    tiny_policy.reseed(3)
    a_arr, _ = c.post_act({**base, "image0": json_numpy_dumps(img)})
    np.testing.assert_array_equal(a_png, a_arr)  # PNG is lossless and decodes to RGB
    obs, steps = _server.parse_act_request({**base, "image0": json_numpy_dumps(_png(img))}, encoded_bgr=True)
    np.testing.assert_array_equal(obs["images"][0], img[..., ::-1])  # the original server's cv2 behaviour
    assert steps == 2


def _valid() -> dict:
    return libero_query(libero_obs(2), "open the top drawer")


def _big_png(w: int, h: int) -> np.ndarray:
    return _png(np.zeros((h, w, 3), np.uint8))


def _bad_b64(payload):
    return {**payload, "proprio": json.dumps({"__numpy__": "%%%not-base64", "dtype": "<f8", "shape": [20]})}


MALFORMED = [  # (name, body builder, status, message fragment)
    ("not json", lambda: b"{not json", 400, "not valid JSON"),
    ("not an object", lambda: b"[1, 2, 3]", 400, "must be a JSON object"),
    ("empty body", lambda: b"", 400, "not valid JSON"),
    ("deep nesting", lambda: b"[" * 100_000 + b"]" * 100_000, 400, "not valid JSON"),
    ("not utf-8", lambda: b'{"a": "\xff\xfe"}', 400, "not valid JSON"),
    ("missing image0", lambda: {k: v for k, v in _valid().items() if k != "image0"}, 400, "missing fields ['image0']"),
    ("missing proprio", lambda: {k: v for k, v in _valid().items() if k != "proprio"}, 400, "'proprio'"),
    ("missing domain", lambda: {k: v for k, v in _valid().items() if k != "domain_id"}, 400, "'domain_id'"),
    ("bad base64", lambda: _bad_b64(_valid()), 400, "not valid base64"),
    ("proprio not json", lambda: {**_valid(), "proprio": "{oops"}, 400, "proprio: not a json-numpy string"),
    ("proprio shape", lambda: {**_valid(), "proprio": json_numpy_dumps(np.zeros(5))}, 400, "proprio: expected shape"),
    ("proprio nan", lambda: {**_valid(), "proprio": json_numpy_dumps(np.full(20, np.nan))}, 400, "NaN"),
    (
        "object dtype",
        lambda: {**_valid(), "proprio": json.dumps({"__numpy__": "AAAA", "dtype": "|O", "shape": [1]})},
        400,
        "not supported",
    ),
    (
        "bytes vs shape",
        lambda: {**_valid(), "image0": json.dumps({"__numpy__": "AAAA", "dtype": "|u1", "shape": [8, 8, 3]})},
        400,
        "do not fit shape",
    ),
    (
        "float image",
        lambda: {**_valid(), "image0": json_numpy_dumps(np.zeros((8, 8, 3), np.float32))},
        400,
        "image0: expected uint8",
    ),
    (
        "image channels",
        lambda: {**_valid(), "image1": json_numpy_dumps(np.zeros((8, 8, 5), np.uint8))},
        400,
        "image1: expected an image of shape",
    ),
    (
        "garbage bytes",
        lambda: {**_valid(), "image1": json_numpy_dumps(np.frombuffer(b"garbage!", np.uint8))},
        400,
        "not a PNG/JPEG",
    ),
    ("image path", lambda: {**_valid(), "image0": "/etc/passwd"}, 400, "not a json-numpy string"),
    ("image null", lambda: {**_valid(), "image0": None}, 400, "view 0"),
    ("pixel range", lambda: {**_valid(), "image0": [[[0, 0, 300]]]}, 400, "0..255"),
    ("unknown domain", lambda: {**_valid(), "domain_id": 99}, 400, "unknown domain 99"),
    ("domain type", lambda: {**_valid(), "domain_id": [3]}, 400, "domain_id: expected an integer"),
    ("steps zero", lambda: {**_valid(), "steps": 0}, 400, "out of range 1..100"),
    ("steps large", lambda: {**_valid(), "steps": 101}, 400, "out of range 1..100"),
    ("steps text", lambda: {**_valid(), "steps": "ten"}, 400, "steps: expected an integer"),
    ("steps bool", lambda: {**_valid(), "steps": True}, 400, "steps: expected an integer"),
    ("instruction type", lambda: {**_valid(), "language_instruction": ["a"]}, 400, "expected a string"),
    (
        "huge declared array",
        lambda: {**_valid(), "image0": json.dumps({"__numpy__": "AAAA", "dtype": "|u1", "shape": [5000, 5000, 3]})},
        413,
        "over the limit",
    ),
    (
        "too many pixels",
        lambda: {**_valid(), "image0": json_numpy_dumps(np.zeros((4097, 2, 3), np.uint8))},
        413,
        "larger than 4096 px",
    ),
    ("huge encoded", lambda: {**_valid(), "image0": json_numpy_dumps(_big_png(5000, 4))}, 413, "larger than 4096 px"),
]


def test_malformed_requests_get_4xx_and_server_survives(server):
    for name, build, status, fragment in MALFORMED:
        body = build()
        code, data = _post(server.url, body if isinstance(body, bytes) else json.dumps(body).encode())
        assert code == status, (name, code, data)
        assert fragment in data["error"], (name, data)
    c = _client.Client(server.host, server.port)
    assert c.health() == {"status": "ok"}
    action, _ = c.post_act(_valid())
    assert action.shape == (30, 20)
    req = urllib.request.Request(server.url + "/act", method="GET")
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(req, timeout=10)
    assert e.value.code == 405


def test_oversized_body_is_a_413_and_the_server_stays_up(tiny_policy):
    app = _server.create_app(tiny_policy, limits=_server.Limits(max_body_bytes=2000), warmup_steps=())
    with _server.BackgroundServer(app) as s:
        code, data = _post(s.url, json.dumps(_valid()).encode())
        assert code == 413 and "over the limit of 2000" in data["error"]
        c = _client.Client(s.host, s.port)
        with pytest.raises(_client.ClientError, match="HTTP 413") as e:
            c.act([np.zeros((8, 8, 3), np.uint8)] * 2, "x" * 3000, np.zeros(20), 3)
        assert e.value.status == 413
        assert c.health() == {"status": "ok"}


def test_concurrent_requests_are_serialized(server, tiny_policy, monkeypatch):
    """Without batching, concurrent requests never overlap inside the policy (one compiled model, one rng stream)."""
    active, most, guard = [0], [0], threading.Lock()
    predict = tiny_policy.predict

    def counting_predict(*args, **kwargs):
        with guard:
            active[0] += 1
            most[0] = max(most[0], active[0])
        try:
            time.sleep(0.02)  # widen the window in which an unserialized second request would enter
            return predict(*args, **kwargs)
        finally:
            with guard:
                active[0] -= 1

    monkeypatch.setattr(tiny_policy, "predict", counting_predict)
    c = _client.Client(server.host, server.port)
    with concurrent.futures.ThreadPoolExecutor(4) as ex:
        outs = list(ex.map(lambda i: c.post_act(libero_query(libero_obs(i), "open the top drawer"))[0], range(6)))
    assert all(o.shape == (30, 20) and np.all(np.isfinite(o)) for o in outs)
    assert most[0] == 1, f"{most[0]} requests ran inside the policy at once"


def test_serve_cli_writes_the_info_file_and_batches_by_default(tiny_ckpt, tmp_path, monkeypatch, capsys):
    calls = []

    def fake_serve(app, sock, log_level, on_listening):
        assert not info.exists(), "a stale info file was left while the model loaded"
        calls.append((app, sock.getsockname()[1]))
        on_listening(*sock.getsockname()[:2])

    monkeypatch.setattr(_server, "serve", fake_serve)
    info = tmp_path / "info" / "info.json"
    info.parent.mkdir()
    info.write_text('{"host": "127.0.0.1", "port": 1}')  # a previous run's
    assert (
        serve.main(
            [
                "--checkpoint",
                tiny_ckpt[0],
                "--port",
                "0",
                "--warmup-steps",
                "--info-file",
                str(info),
                "--log-level",
                "warning",
                "--noise-scale",
                "0.5",
            ]
        )
        == 0
    )
    ((app, port),) = calls
    assert app.state.batcher.policy.sampler.noise_scale == 0.5
    assert port > 0 and json.loads(info.read_text()) == {"host": "127.0.0.1", "port": port}
    assert {r.path for r in app.routes} >= {"/act", "/health", "/metadata"}
    # Batching is on by default (max batch 16), says so at start-up, and the batcher is closed when serving ends.
    assert app.state.batcher.config == _batching.BatchConfig(window_ms=5.0, max_batch=16, hold_ms=25.0)
    assert "dynamic batching on: up to 16 concurrent requests" in capsys.readouterr().err
    assert app.state.batcher._closed
    with pytest.raises(SystemExit):
        serve.parse_args([])  # --checkpoint is required


def test_batching_flags_map_to_batch_configs_and_bad_values_exit(capsys):
    def config(*flags):
        return serve.batch_config(serve.parse_args(["--checkpoint", "w", *flags]))

    assert config("--max-batch", "1") is None  # the lock path
    assert "one request at a time" in serve.describe_batching(None)
    assert config("--max-batch", "8", "--batch-window-ms", "2") == _batching.BatchConfig(2.0, 8, 25.0)
    assert config("--batch-window-ms", "40") == _batching.BatchConfig(40.0, 16, 40.0)  # hold follows a long window
    assert config("--batch-hold-ms", "10").hold_ms == 10.0
    for bad, msg in (
        (["--max-batch", "0"], "--max-batch 0: must be >= 1"),
        (["--batch-window-ms", "-1"], "--batch-window-ms -1.0: must be >= 0"),
        (["--batch-window-ms", "9", "--batch-hold-ms", "3"], "--batch-hold-ms 3.0 must be >= --batch-window-ms"),
    ):
        with pytest.raises(SystemExit):
            config(*bad)
        assert msg in capsys.readouterr().err


def test_server_without_the_serve_extra_names_the_extra():
    code = (
        "import sys; sys.modules['fastapi'] = None\n"
        "try:\n    import xvla_jax.serving.server\nexcept ModuleNotFoundError as e:\n    print(e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120).stdout
    assert "needs the 'serve' extra" in out and "pip install -e '.[serve]'" in out


def test_a_taken_port_fails_before_the_model_loads(tiny_ckpt, capsys):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(SystemExit) as e:
            serve.main(["--checkpoint", "/nonexistent/ckpt", "--port", str(port)])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert f"cannot listen on 127.0.0.1:{port}" in err and "ckpt" not in err


def test_a_taken_ipv6_port_is_named_with_brackets():
    if not socket.has_ipv6:
        pytest.skip("no IPv6 in this Python")
    with socket.socket(socket.AF_INET6) as taken:
        try:
            taken.bind(("::1", 0))
        except OSError as e:
            pytest.skip(f"no IPv6 loopback here: {e}")
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(ValueError, match=rf"cannot listen on \[::1\]:{port}: "):
            _server.bind_socket("::1", port)


@pytest.mark.slow
def test_the_serve_command_answers_over_http_and_stops_on_sigint(tiny_ckpt, tmp_path):
    """`python -m xvla_jax.serve` as users run it: the info file appears once the port accepts connections and
    names the port picked (`--port 0`), `/health` and `/act` answer on kept-alive connections, SIGINT exits 0."""
    info = tmp_path / "info.json"
    cmd = [sys.executable, "-m", "xvla_jax.serve", "--checkpoint", tiny_ckpt[0], "--port", "0"]
    cmd += ["--info-file", str(info), "--max-batch", "2", "--warmup-steps", "10", "--log-level", "warning"]
    env = dict(os.environ, XVLA_JAX_MALLOC="system")
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 240
        while not info.exists():
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "no info file after 240 s"
            time.sleep(0.2)
        where = json.loads(info.read_text())
        assert where["host"] == "127.0.0.1" and where["port"] > 0
        c = _client.Client(where["host"], where["port"])
        assert c.health()["status"] == "ok"
        actions, _ = c.post_act(libero_query(libero_obs(0), "open the top drawer"))
        again, _ = c.post_act(libero_query(libero_obs(1), "open the top drawer"))
        assert actions.shape == again.shape == (30, 20) and np.all(np.isfinite(actions))
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
    err = proc.stderr.read()
    assert code == 0, err
    assert f"listening on http://127.0.0.1:{where['port']}" in err
