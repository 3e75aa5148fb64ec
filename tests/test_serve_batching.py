"""Dynamic batching: batched requests give each request its own reproducible noise; the batched request form."""

from __future__ import annotations

import json
import threading
import urllib.request

import numpy as np
import pytest
from policy_fixtures import observation

from xvla_jax.serving import batching as _batching
from xvla_jax.serving import client as _client
from xvla_jax.serving import server as _server

STEPS = 10  # the default: the unbatched (10, 1) sampler test_serve.py compiled is reused by the predict checks
# A long window: concurrent test requests meet.
CONFIG = _batching.BatchConfig(window_ms=300.0, max_batch=2, hold_ms=300.0)


def payload(i: int, **extra) -> dict:
    ob = observation(i)
    return {**_client.act_payload(ob["images"], ob["instruction"], ob["proprio"], 3, STEPS), **extra}


@pytest.fixture(scope="module")
def batched_server(tiny_policy):
    app = _server.create_app(tiny_policy, warmup_steps=(STEPS,), batching=CONFIG)
    with _server.BackgroundServer(app) as s:
        yield s, app.state.batcher
    app.state.batcher.close()


def test_batch_buckets_are_powers_of_two_up_to_max_batch():
    assert _batching.BatchConfig(max_batch=5).buckets == (1, 2, 4, 8)
    assert _batching.BatchConfig(max_batch=1).buckets == (1,)
    assert [_batching.BatchConfig(max_batch=16).bucket(n) for n in (1, 2, 3, 5, 16)] == [1, 2, 4, 8, 16]
    with pytest.raises(ValueError, match="max_batch"):
        _batching.BatchConfig(max_batch=0)


def test_batched_requests_keep_per_request_noise(batched_server, tiny_policy):
    srv, batcher = batched_server
    c = _client.Client(srv.host, srv.port)
    alone = [c.post_act(payload(i, seed=100 + i))[0] for i in range(3)]  # one at a time: bucket 1
    ob = observation(0)
    want = tiny_policy.predict({**ob, "domain": 3}, num_steps=STEPS, seed=100)
    np.testing.assert_allclose(alone[0], want, atol=1e-5)  # a lone request draws what Policy.predict draws

    n_calls = len(batcher.batch_sizes)
    got: dict[int, np.ndarray] = {}

    def post(i):
        got[i] = c.post_act(payload(i, seed=100 + i))[0]

    threads = [threading.Thread(target=post, args=(i,)) for i in (1, 2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert sum(batcher.batch_sizes[n_calls:]) == 2  # (one call of 2 unless the scheduler kept them apart)
    for i in (1, 2):
        np.testing.assert_allclose(got[i], alone[i], atol=1e-5)  # the companion does not change a request's noise

    n_calls = len(batcher.batch_sizes)
    chunks, headers = c.post_act_batch([payload(2, seed=102), payload(0, seed=100), payload(1, seed=101)])
    assert batcher.batch_sizes[n_calls:] == [2, 1]  # max_batch 2: the batched form fills one call, then the rest
    for a, i in zip(chunks, (2, 0, 1)):
        np.testing.assert_allclose(a, alone[i], atol=1e-5)  # batched with others = alone
    assert "batch;desc=" in headers["server-timing"]


def test_unseeded_requests_follow_the_policy_stream(batched_server, tiny_policy):
    srv, _ = batched_server
    c = _client.Client(srv.host, srv.port)
    tiny_policy.reseed(7)
    a, _ = c.post_act(payload(0))
    b, _ = c.post_act(payload(0))
    tiny_policy.reseed(7)
    ob = {**observation(0), "domain": 3}
    np.testing.assert_allclose(a, tiny_policy.predict(ob, num_steps=STEPS), atol=1e-5)
    np.testing.assert_allclose(b, tiny_policy.predict(ob, num_steps=STEPS), atol=1e-5)
    assert np.abs(a - b).max() > 1e-3  # fresh noise per request


def test_batched_server_answers_the_original_protocol_and_names_bad_batched_requests(batched_server):
    srv, _ = batched_server

    def post(body) -> tuple[int, dict]:
        req = urllib.request.Request(
            srv.url + "/act",
            data=json.dumps(body).encode(),
            method="POST",
            headers={"Content-Type": "application/json"},
        )
        try:
            with urllib.request.urlopen(req, timeout=60) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read())

    status, data = post(payload(0))
    assert status == 200 and list(data) == ["action"] and np.asarray(data["action"]).shape == (30, 20)
    bad = payload(1)
    del bad["image0"]
    status, data = post([payload(0), bad])
    assert status == 400 and data["error"].startswith("observations[1]: missing fields ['image0']")
    assert post([])[0] == 400
    status, data = post(payload(0, seed=-1))
    assert status == 400 and "seed=-1" in data["error"]
