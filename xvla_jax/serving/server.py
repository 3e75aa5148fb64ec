"""HTTP action server speaking the original X-VLA protocol (`models/modeling_xvla.py: XVLA._build_app`).

    python -m xvla_jax.serve --checkpoint runs/demo --port 8010

`POST /act` takes the original JSON payload and answers `{"action": [[...] x chunk_len]}`:

    proprio               json-numpy string (or object / list) of the 20-d aligned state (or the domain's raw one)
    language_instruction  string
    image0 [image1 image2] json-numpy uint8 [h, w, 3] RGB, or 1-D uint8 encoded PNG/JPEG bytes
    domain_id             int (a registry name also works)
    steps                 int, optional, default 10, 1..100
    seed                  int, optional (an addition): 0..2**32-1 fixes this request's noise; else the server's stream

Differences from the original, all on malformed input: errors are 400 (413 when over a size limit) with
`{"error": <what and where>}` instead of a generic "Request failed"; image fields holding a file path are refused;
encoded bytes are decoded to RGB (the original's `cv2.imdecode` fed BGR; `encoded_bgr=True` reproduces that).
`GET /health` and `GET /metadata` are additions, and so is the batched form: a JSON *array* of such payloads
(at most `Limits.max_batch_items`) answers `{"actions": [<chunk>, ...]}` in the same order.

With `create_app(..., batching=BatchConfig())` requests are batched dynamically (`serving/batching.py`): those
arriving within `window_ms` of each other (up to `max_batch`) are decoded and preprocessed in parallel and sampled
in one call of the compiled sampler, each with its own noise; without it (the default) one request at a time is
served under a lock. Each request's latency is logged and returned in a `Server-Timing` header.
"""

from __future__ import annotations

import asyncio
import dataclasses
import io
import json
import logging
import socket
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any, Self

import numpy as np

try:
    from fastapi import FastAPI, Request
    from fastapi.responses import JSONResponse, Response
    from starlette.concurrency import run_in_threadpool
    from starlette.requests import ClientDisconnect
except ModuleNotFoundError as e:  # training installs stay lean: the server is the `serve` extra
    raise ModuleNotFoundError(
        f"the action server needs the 'serve' extra ({e.name} is not installed): pip install -e '.[serve]'"
    ) from e

from xvla_jax import policy as _policy
from xvla_jax.data import images as _images
from xvla_jax.serving import batching as _batching
from xvla_jax.serving import json_numpy as _jn

log = logging.getLogger(__name__)

IMAGE_KEYS = ("image0", "image1", "image2")


@dataclasses.dataclass(frozen=True)
class Limits:
    """Request limits; over a size limit → 413, other violations → 400."""

    max_body_bytes: int = 160 << 20  # three 32 MB images in base64 plus JSON
    max_drain_bytes: int = 64 << 20  # an oversized body is read (and dropped) up to this much more, then cut
    max_image_bytes: int = 32 << 20  # one decoded image array, or one encoded image
    max_image_side: int = 4096  # pixels, height or width
    max_proprio_bytes: int = 1 << 16
    max_instruction_chars: int = 8192
    min_steps: int = 1
    max_steps: int = 100
    default_steps: int = 10  # every official client sends 10
    max_batch_items: int = 64  # observations in one batched (JSON array) request


class RequestError(Exception):
    """A request the server refuses; `status` is the HTTP code."""

    def __init__(self, message: str, status: int = 400):
        super().__init__(message)
        self.status = status


def _image(value: Any, key: str, limits: Limits, encoded_bgr: bool) -> np.ndarray:
    """One image field → uint8 [h, w, 3] RGB."""
    try:
        a = _jn.decode(value, key, max_bytes=limits.max_image_bytes)
    except _jn.WireFormatError as e:
        raise RequestError(str(e), 413 if isinstance(e, _jn.ArrayTooLarge) else 400) from None
    if a.ndim == 1:  # encoded PNG/JPEG bytes
        if a.dtype != np.uint8:
            raise RequestError(f"{key}: a 1-D image must be uint8 encoded bytes, got {a.dtype}")
        return _decode_bytes(a.tobytes(), key, limits, encoded_bgr)
    if a.dtype.kind in "iu" and a.dtype != np.uint8:  # lists arrive as int64
        if a.size and (a.min() < 0 or a.max() > 255):
            raise RequestError(f"{key}: integer pixel values must be in 0..255, got {a.min()}..{a.max()}")
        a = a.astype(np.uint8)
    if a.dtype != np.uint8:
        raise RequestError(f"{key}: expected uint8 pixels, got {a.dtype} (send json_numpy of a uint8 HWC array)")
    if a.ndim == 2:  # grayscale: the original's processor converts to RGB
        a = np.repeat(a[..., None], 3, axis=-1)
    if a.ndim != 3 or a.shape[-1] not in (3, 4) or 0 in a.shape:
        raise RequestError(f"{key}: expected an image of shape [h, w, 3], got {list(a.shape)}")
    if max(a.shape[:2]) > limits.max_image_side:
        raise RequestError(f"{key}: image {a.shape[1]}x{a.shape[0]} is larger than {limits.max_image_side} px", 413)
    return np.ascontiguousarray(a[..., :3])


def _decode_bytes(data: bytes, key: str, limits: Limits, encoded_bgr: bool) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as probe:  # header only: refuse huge images before decoding them
            w, h = probe.size
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise RequestError(f"{key}: {len(data)} bytes are not a PNG/JPEG image ({e})") from None
    if max(w, h) > limits.max_image_side:
        raise RequestError(f"{key}: encoded image {w}x{h} is larger than {limits.max_image_side} px", 413)
    try:
        rgb = np.asarray(_images.decode(data, key), dtype=np.uint8)
    except ValueError as e:
        raise RequestError(str(e)) from None
    return np.ascontiguousarray(rgb[..., ::-1]) if encoded_bgr else rgb


def _int_field(payload: dict, key: str, default: int | None = None) -> int:
    if key not in payload:
        if default is None:
            raise RequestError(f"missing field {key!r}")
        return default
    v = payload[key]
    if isinstance(v, bool):
        raise RequestError(f"{key}: expected an integer, got {v!r}")
    if isinstance(v, float) and v.is_integer():
        return int(v)
    if isinstance(v, str) and v.strip().lstrip("-").isdigit():
        return int(v)
    if not isinstance(v, int):
        raise RequestError(f"{key}: expected an integer, got {type(v).__name__} {str(v)[:40]!r}")
    return v


def parse_act_request(
    payload: Any, limits: Limits = Limits(), *, encoded_bgr: bool = False
) -> tuple[dict[str, Any], int]:
    """The `/act` JSON payload → (policy observation dict, steps); `RequestError` on anything malformed."""
    if not isinstance(payload, dict):
        raise RequestError(f"request body must be a JSON object, got {type(payload).__name__}")
    missing = [k for k in ("proprio", "language_instruction", "image0", "domain_id") if k not in payload]
    if missing:
        raise RequestError(
            f"missing fields {missing}; the payload needs proprio, language_instruction, image0 "
            f"(+ image1, image2), domain_id, and optionally steps"
        )
    text = payload["language_instruction"]
    if not isinstance(text, str):
        raise RequestError(f"language_instruction: expected a string, got {type(text).__name__}")
    if len(text) > limits.max_instruction_chars:
        raise RequestError(f"language_instruction: {len(text)} characters, over {limits.max_instruction_chars}", 413)
    steps = _int_field(payload, "steps", limits.default_steps)
    if not limits.min_steps <= steps <= limits.max_steps:
        raise RequestError(f"steps={steps} is out of range {limits.min_steps}..{limits.max_steps}")
    domain = payload["domain_id"]
    if not isinstance(domain, str):
        domain = _int_field(payload, "domain_id")
    try:
        proprio = _jn.decode(payload["proprio"], "proprio", max_bytes=limits.max_proprio_bytes)
    except _jn.WireFormatError as e:
        raise RequestError(str(e)) from None
    if proprio.dtype.kind not in "biuf":
        raise RequestError(f"proprio: expected numbers, got {proprio.dtype}")
    images = [_image(payload[k], k, limits, encoded_bgr) if payload.get(k) is not None else None for k in IMAGE_KEYS]
    while images and images[-1] is None:
        images.pop()
    obs = {"images": images, "instruction": text, "proprio": proprio.astype(np.float64), "domain": domain}
    return obs, steps


def _error(message: str, status: int) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


def parse_seed(payload: Mapping[str, Any]) -> int | None:
    """The optional `seed` field: None, or an integer in 0..2**32-1."""
    if payload.get("seed") is None:
        return None
    seed = _int_field(payload, "seed")
    if not 0 <= seed < 2**32:
        raise RequestError(f"seed={seed} is out of range 0..{2**32 - 1}")
    return seed


def _parse_body(body: bytes, limits: Limits, encoded_bgr: bool) -> tuple[list[tuple[dict, int, int | None]], bool]:
    """The body → ([(observation, steps, seed)], batched form?)."""
    try:
        payload = json.loads(body)
    except (ValueError, RecursionError) as e:  # UnicodeDecodeError is a ValueError
        raise RequestError(f"request body is not valid JSON ({type(e).__name__}: {str(e)[:200]})") from None
    if not isinstance(payload, list):
        obs, steps = parse_act_request(payload, limits, encoded_bgr=encoded_bgr)
        return [(obs, steps, parse_seed(payload))], False
    if not 1 <= len(payload) <= limits.max_batch_items:
        raise RequestError(
            f"a batched request holds 1..{limits.max_batch_items} observations, got {len(payload)}",
            413 if len(payload) else 400,
        )
    out = []
    for i, p in enumerate(payload):
        try:
            obs, steps = parse_act_request(p, limits, encoded_bgr=encoded_bgr)
            out.append((obs, steps, parse_seed(p)))
        except RequestError as e:
            raise RequestError(f"observations[{i}]: {e}", e.status) from None
    return out, True


def create_app(
    policy: _policy.Policy,
    *,
    limits: Limits = Limits(),
    encoded_bgr: bool = False,
    warmup_steps: tuple[int, ...] = (10,),
    batching: _batching.BatchConfig | None = None,
) -> FastAPI:
    """FastAPI app serving `policy`; compiles (and runs once) the sampler for `warmup_steps` (every batch-size
    bucket when batching) before returning. `batching=BatchConfig()` turns dynamic batching on."""
    batcher = None
    if batching is not None:
        batcher = _batching.Batcher(policy, batching)
        batcher.warmup(tuple(warmup_steps))
    else:
        for n in warmup_steps:
            policy.warmup(n)
    lock = threading.Lock()  # unbatched: one compiled model; JAX calls and the policy's rng stream are serialized
    meta = {
        **policy.metadata(),
        "steps": {"default": limits.default_steps, "min": limits.min_steps, "max": limits.max_steps},
        "limits": dataclasses.asdict(limits),
        "protocol": "X-VLA POST /act (json-numpy fields)",
        "batching": dataclasses.asdict(batching) | {"buckets": list(batching.buckets)} if batching else None,
    }
    app = FastAPI(title="xvla_jax action server")
    app.state.batcher = batcher

    def run_locked(obs: dict, steps: int, seed: int | None) -> tuple[np.ndarray, dict]:
        with lock:
            t = time.perf_counter()
            actions = policy.predict(obs, num_steps=steps, seed=seed)
            return actions, {
                **policy.last_timings,
                "queue_ms": 0.0,
                "batch": 1,
                "wait_ms": 1e3 * (time.perf_counter() - t),
            }

    def act(body: bytes, arrival: _batching.Arrival | None = None) -> JSONResponse:
        t0 = time.perf_counter()
        try:
            if batcher is not None:
                try:
                    items, batched = _parse_body(body, limits, encoded_bgr)
                    t1 = time.perf_counter()
                    futures = [batcher.submit(obs, steps=steps, seed=seed) for obs, steps, seed in items]
                finally:
                    if arrival is not None:
                        arrival.done()  # queued (or refused): no longer something an open batch should wait for
                results = [f.result() for f in futures]
            else:
                items, batched = _parse_body(body, limits, encoded_bgr)
                t1 = time.perf_counter()
                results = [run_locked(obs, steps, seed) for obs, steps, seed in items]
        except _policy.PolicyInputError as e:
            raise RequestError(str(e)) from None
        chunks = [a for a, _ in results]
        if not all(np.all(np.isfinite(a)) for a in chunks):  # a broken checkpoint, not a bad request
            raise RequestError("the model produced non-finite actions (NaN/Inf); check the checkpoint", 500)
        total = 1e3 * (time.perf_counter() - t0)
        info = results[0][1]
        pre = sum(r[1]["preprocess_ms"] for r in results)
        log.info(
            "POST /act domain=%s steps=%d n=%d -> %s in %.1f ms (decode %.1f, preprocess %.1f, queue %.1f, "
            "sample %.1f, batch %d)",
            items[0][0]["domain"],
            items[0][1],
            len(items),
            list(chunks[0].shape),
            total,
            1e3 * (t1 - t0),
            pre,
            info["queue_ms"],
            info["sample_ms"],
            info["batch"],
        )
        header = (
            f"decode;dur={1e3 * (t1 - t0):.2f}, preprocess;dur={pre:.2f}, queue;dur={info['queue_ms']:.2f}, "
            f"sample;dur={info['sample_ms']:.2f}, total;dur={total:.2f}, batch;desc={info['batch']}"
        )
        # float64: the same numbers as the original server's `a.tolist()` (float32 values, shortest float64 repr)
        chunks = [np.ascontiguousarray(a, dtype=np.float64) for a in chunks]
        body = {"actions": chunks} if batched else {"action": chunks[0]}
        return Response(_jn.dumps_body(body), media_type="application/json", headers={"Server-Timing": header})

    @app.post("/act")
    async def act_endpoint(request: Request):
        t0 = time.perf_counter()
        # Arrived from the first byte: an open batch waits for this request while its body is read and decoded.
        arrival = batcher.arrival() if batcher is not None else None
        try:
            body = await _read_body(request, limits)
            return await run_in_threadpool(act, body, arrival)
        except RequestError as e:
            log.warning("POST /act -> %d in %.1f ms: %s", e.status, 1e3 * (time.perf_counter() - t0), e)
            return _error(str(e), e.status)
        except ClientDisconnect:  # the client went away mid-body: nothing to answer, not a server fault
            log.info(
                "POST /act: client %s disconnected after %.1f ms, before sending the whole body",
                request.client.host if request.client else "?",
                1e3 * (time.perf_counter() - t0),
            )
            return _error("client disconnected", 400)
        except Exception as e:
            log.exception("POST /act failed")
            return _error(f"internal error: {type(e).__name__}: {e}", 500)
        finally:
            if arrival is not None:
                arrival.done()

    @app.get("/health")
    def health():
        return {"status": "ok"}

    @app.get("/metadata")
    def metadata():
        return meta

    return app


async def _read_body(request: Request, limits: Limits) -> bytes:
    """The body, or a 413 once it passes `max_body_bytes`. The rest is read and dropped (up to `max_drain_bytes`)
    before answering, so the client sees the 413 instead of a connection reset in the middle of its upload."""
    n = request.headers.get("content-length")
    declared = int(n) if n is not None and n.isdigit() else None
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size <= limits.max_body_bytes:
            chunks.append(chunk)
        elif size > limits.max_body_bytes + limits.max_drain_bytes:
            break
    if size > limits.max_body_bytes or (declared is not None and declared > limits.max_body_bytes):
        raise RequestError(
            f"request body is {max(size, declared or 0)} bytes, over the limit of {limits.max_body_bytes}", 413
        )
    return b"".join(chunks)


def netloc(host: str, port: int) -> str:
    """`host:port` as a URL writes it: an IPv6 address in brackets."""
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def bind_socket(host: str, port: int) -> socket.socket:
    """A TCP socket bound to `(host, port)`, not yet listening (connections are refused until `serve` runs), so a
    taken port fails before a model is loaded and compiled; port 0 picks a free one (`getsockname()`)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # IPPROTO_TCP named: asyncio sets TCP_NODELAY on accepted connections only then (proto 0 is skipped), and
    # without it a kept-alive client waits for a 40-ms delayed ACK between a response's headers and body
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as e:
        sock.close()
        msg = f"cannot listen on {netloc(host, port)}: {e.strerror} (another server there? choose --port)"
        raise ValueError(msg) from e
    return sock


def serve(
    app: FastAPI,
    sock: socket.socket,
    log_level: str = "info",
    on_listening: Callable[[str, int], None] | None = None,
) -> None:
    """Run the app on the bound `sock` in the foreground until SIGINT/SIGTERM. `on_listening(host, port)` runs
    once the socket accepts connections (they queue until the event loop serves them), with the port bound."""
    import uvicorn

    host, port = sock.getsockname()[:2]
    sock.listen(2048)  # uvicorn's default backlog
    if on_listening is not None:
        on_listening(host, port)
    server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level=log_level))
    try:
        server.run(sockets=[sock])
    except KeyboardInterrupt:  # a second Ctrl-C while shutting down
        pass
    finally:
        sock.close()


class BackgroundServer:
    """Runs an app on a loopback port in a thread (tests, benchmarks): `with BackgroundServer(app) as s: s.url`."""

    def __init__(
        self,
        app: FastAPI,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        start_timeout: float = 30.0,
        log_level: str = "warning",
    ):
        import uvicorn

        self._sock = bind_socket(host, port)  # bound here, so the port is known and cannot be taken in between
        self.host, self.port = self._sock.getsockname()[:2]
        self._server = uvicorn.Server(uvicorn.Config(app, log_level=log_level, lifespan="off"))
        self._thread = threading.Thread(target=self._run, name=f"xvla-server-{self.port}", daemon=True)
        self._timeout = start_timeout
        self._error: BaseException | None = None

    def _run(self):
        try:
            asyncio.run(self._server.serve(sockets=[self._sock]))
        except BaseException as e:
            self._error = e

    @property
    def url(self) -> str:
        return f"http://{netloc(self.host, self.port)}"

    def start(self) -> Self:
        self._thread.start()
        deadline = time.monotonic() + self._timeout
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"server on {self.url} did not start within {self._timeout}s: {self._error!r}")
            time.sleep(0.02)
        return self

    def stop(self, timeout: float = 10.0) -> None:
        self._server.should_exit = True
        if self._thread.is_alive():
            self._thread.join(timeout)
        self._sock.close()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
