"""`python -m xvla_jax.inspect`: fake devices from the mesh, AOT memory plan, JSON last line."""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(*args):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    return subprocess.run(
        [sys.executable, "-m", "xvla_jax.inspect", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.mark.slow  # ~15 s: a subprocess compiles a sharded plan
def test_inspect_json_reports_mesh_params_and_fsdp_shrinks_per_device_state():
    r = _run(
        "--config",
        "configs/demo.py",
        "--mesh",
        "data=1,fsdp=4",
        "--batch",
        "8",
        "--json",
        "--config.model.transformer.hidden_size=64",
        "--config.sharding_min_bytes=0",
    )
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["mesh"] == {"data": 1, "fsdp": 4}  # 4 fake devices, set before JAX initialised
    assert out["params"]["total"] > out["params"]["transformer"] > 0
    pd = out["per_device_bytes"]
    assert set(pd) == {"arguments", "outputs", "temporaries", "total"}
    assert pd["total"] >= pd["arguments"] > 0
    # fsdp=4 with no size threshold: the state per device is well below the replicated state
    full = 3 * 4 * out["params"]["total"]  # params + 2 Adam moments, fp32
    assert out["state_bytes_per_device"] < 0.5 * full
