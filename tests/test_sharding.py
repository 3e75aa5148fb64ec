"""Mesh construction and logical-rule → NamedSharding resolution (no train-step compiles)."""

import jax
import numpy as np
import pytest
from jax.sharding import AxisType
from jax.sharding import PartitionSpec as P
from training_fixtures import mesh, micro_config

from xvla_jax import sharding
from xvla_jax.training import optimizer, state


def test_make_mesh_fills_and_is_auto():
    m = sharding.make_mesh([("data", 2), ("fsdp", -1), ("tensor", 1)])
    assert dict(m.shape) == {"data": 2, "fsdp": 4, "tensor": 1}
    assert all(t == AxisType.Auto for t in m.axis_types)
    assert sharding.parse_mesh_arg("data=2,fsdp=4") == [("data", 2), ("fsdp", 4)]


@pytest.mark.parametrize(
    "axes,msg",
    [
        ([("data", 3), ("fsdp", -1)], "not divisible"),
        ([("data", 2), ("fsdp", 2)], "multiply to 4"),
        ([("data", -1), ("fsdp", -1)], "at most one -1"),
    ],
)
def test_impossible_mesh_shapes_are_refused_with_the_reason(axes, msg):
    with pytest.raises(ValueError, match=msg):
        sharding.make_mesh(axes)


def test_indivisible_small_or_reused_axes_fall_back_to_unsharded():
    m = mesh((2, 2, 2))
    rules = sharding.DEFAULT_RULES
    assert sharding.logical_to_mesh(("embed", "mlp"), (8, 16), m, rules) == P("fsdp", "tensor")
    # indivisible dim stays unsharded, the other one is still sharded
    assert sharding.logical_to_mesh(("embed", "mlp"), (7, 16), m, rules) == P(None, "tensor")
    # small tensors are replicated
    assert sharding.logical_to_mesh(("embed", "mlp"), (8, 16), m, rules, min_bytes=1 << 20) == P()
    # a mesh axis is used once: batch takes fsdp, embed then stays unsharded
    assert sharding.logical_to_mesh(("batch", "embed"), (8, 8), m, rules) == P(("data", "fsdp"))
    with pytest.raises(ValueError, match="no sharding rule"):
        sharding.logical_to_mesh(("bogus",), (8,), m, rules)


def test_param_shardings_follow_rules():
    cfg = micro_config()
    s = state.setup(cfg, optimizer.OptimizerConfig(), mesh((2, 2, 2)), sharding.DEFAULT_RULES, min_bytes=0)
    sh = s.model_param_shardings["transformer"]
    assert sh["blocks"]["blocks"]["attn"]["qkv_kernel"].spec == P(None, "fsdp", None, "tensor")
    assert sh["blocks"]["blocks"]["mlp"]["fc2"]["kernel"].spec == P(None, "tensor", "fsdp")
    # per-domain tables are replicated by path (gathered per sample), whatever their logical names say
    assert sh["soft_prompts"]["table"].spec == P()
    assert sh["action_encoder"]["kernel"].spec == P()
    # Adam moments mirror the params' shardings (no silent replication)
    mu = s.shardings.opt_state[1].mu["transformer"]["blocks"]["blocks"]["mlp"]["fc1"]["kernel"]
    assert mu.spec == P(None, "fsdp", "tensor")
    lines = sharding.report(s.model_param_shapes, s.model_param_shardings, min_bytes=0)
    assert any("qkv_kernel" in ln and "MiB/device" in ln for ln in lines)


def test_batch_size_must_divide_over_the_batch_shards():
    m = mesh((2, 2, 2))
    sharding.check_batch_size(8, m, sharding.DEFAULT_RULES)
    with pytest.raises(ValueError, match="not divisible by the 4 batch shards"):
        sharding.check_batch_size(6, m, sharding.DEFAULT_RULES)


def test_bytes_per_device_halves_with_fsdp():
    x = {"w": jax.ShapeDtypeStruct((64, 64), np.float32)}
    m = mesh((1, 2, 1))
    sh = {"w": jax.sharding.NamedSharding(m, P("fsdp"))}
    assert sharding.bytes_per_device(x, sh) == 64 * 64 * 4 // 2
