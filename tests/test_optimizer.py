"""X-VLA optimizer recipe: groups, schedule, freeze phase as LR 0, global clip over all params."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from training_fixtures import make_setup, micro_config

from xvla_jax.training import fake_data, optimizer, schedule, state, step


def test_every_parameter_path_falls_in_one_optimizer_group():
    g = optimizer.group_of
    assert g("encoder.text.blocks.attn.qkv_kernel") == "vlm"
    assert g("transformer.soft_prompts.table") == "soft_prompts"
    assert g("transformer.action_encoder.kernel") == "action_heads"
    assert g("transformer.action_decoder.bias") == "action_heads"
    for p in (
        "transformer.blocks.blocks.mlp.fc1.kernel",
        "transformer.vlm_proj.kernel",
        "transformer.aux_visual_proj.bias",
        "transformer.pos_emb",
        "transformer.norm.scale",
    ):
        assert g(p) == "core"
    assert g("lora.encoder.vision.blocks.attn.qkv_kernel.a") == "vlm"
    with pytest.raises(ValueError, match="cannot assign"):
        g("head.kernel")


def test_two_step_schedule_freezes_warms_up_and_decays_to_the_floor():
    c = schedule.ScheduleConfig(
        lr=1e-4,
        learning_coef=0.1,
        freeze_steps=10,
        warmup_steps=10,
        use_cosine_decay=True,
        min_lr_ratio=0.1,
        total_steps=120,
    )
    lr = lambda s: {k: float(v) for k, v in schedule.group_lrs(s, c).items()}
    s0 = lr(0)
    assert s0["vlm"] == 0.0 and s0["core"] == 0.0
    assert s0["soft_prompts"] == pytest.approx(1e-5) and s0["action_heads"] == pytest.approx(1e-4)
    assert lr(9)["core"] == 0.0
    assert lr(10)["core"] == pytest.approx(1e-5)  # warm-up (step+1)/warmup from the end of the freeze
    assert lr(14)["vlm"] == pytest.approx(0.5 * 1e-5)
    assert lr(19)["core"] == pytest.approx(1e-4)
    assert lr(120)["core"] == pytest.approx(1e-5)  # cosine floor = min_lr_ratio * base
    assert 1e-5 < lr(70)["core"] < 1e-4
    const = schedule.ScheduleConfig(lr=1e-4, learning_coef=0.1)
    assert float(schedule.group_lrs(5, const)["vlm"]) == pytest.approx(1e-5)


def test_a_traced_schedule_length_gives_the_lrs_of_the_schedule_configured_with_it():
    c = schedule.ScheduleConfig(lr=1e-4, freeze_steps=3, warmup_steps=4, use_cosine_decay=True, total_steps=10)
    traced = jax.jit(lambda s, n: schedule.group_lrs(s, c, n))
    for total in (8, 50, 1000):
        configured = dataclasses.replace(c, total_steps=total)
        for s in (0, 5, 7, 20, 49, 999, 2000):
            got, want = traced(s, jnp.int32(total)), schedule.group_lrs(s, configured)
            # one fused program against op-by-op: equal up to the last bit of a cos
            want = {k: pytest.approx(float(v), rel=1e-6, abs=1e-12) for k, v in want.items()}
            assert {k: float(v) for k, v in got.items()} == want, (total, s)


def test_the_step_input_refuses_a_schedule_without_steps():
    s = make_setup(micro_config())
    assert int(step.total_steps_input(s, 7)) == 7 and step.total_steps_input(s, 7).dtype == jnp.int32
    with pytest.raises(ValueError, match="total_steps=0"):
        step.total_steps_input(s, 0)


def test_optimizer_from_dict_refuses_unknown_keys():
    with pytest.raises(ValueError, match="unknown keys"):
        optimizer.from_dict({"lr": 1e-3, "betas": (0.9, 0.9)})


def test_adamw_matches_optax_adamw():
    """Group LR = 1 everywhere → identical to optax.adamw with the same hyper-parameters."""
    params = {"transformer": {"blocks": {"w": np.ones((3, 2), np.float32)}}}
    grads = {"transformer": {"blocks": {"w": np.full((3, 2), 0.3, np.float32)}}}
    c = optimizer.OptimizerConfig(
        weight_decay=0.01, clip_norm=0.0, schedule=schedule.ScheduleConfig(lr=1e-2, learning_coef=1.0)
    )
    tx = optimizer.make(c, params)
    ref = optax.adamw(1e-2, b1=0.9, b2=0.95, eps=1e-8, weight_decay=0.01)
    u1, _ = tx.update(grads, tx.init(params), params)
    u2, _ = ref.update(grads, ref.init(params), params)
    np.testing.assert_allclose(u1["transformer"]["blocks"]["w"], u2["transformer"]["blocks"]["w"], rtol=1e-6)


@pytest.fixture(scope="module")
def frozen_run():
    cfg = micro_config()
    s = make_setup(cfg, lr=1e-2, learning_coef=0.5, freeze_steps=100)
    p0 = state.init_model_params(s, 0)
    host0 = jax.device_get(p0)
    st = state.create(s, p0, 0)
    fn = step.compile_train_step(s, 8)
    it = fake_data.FakeIterator(cfg, 8)
    ms = []
    for _ in range(2):
        st, m = fn(st, step.put_batch(s, next(it)), step.total_steps_input(s))
        ms.append(jax.device_get(m))
    return host0, st, ms


def _changed(a, b):
    return float(
        max(np.max(np.abs(np.asarray(x) - np.asarray(y))) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    )


def test_freeze_phase_moves_only_prompts_and_heads(frozen_run):
    host0, st, ms = frozen_run
    p = jax.device_get(st.params)
    assert _changed(host0["encoder"], p["encoder"]) == 0.0
    for k in ("blocks", "vlm_proj", "aux_visual_proj", "pos_emb", "norm"):
        assert _changed(host0["transformer"][k], p["transformer"][k]) == 0.0, k
    for k in ("soft_prompts", "action_encoder", "action_decoder"):
        assert _changed(host0["transformer"][k], p["transformer"][k]) > 0.0, k
    # LR 0, not a stop-gradient: the frozen groups' Adam moments accumulate
    mu = jax.device_get(st.opt_state[1].mu)
    assert float(np.abs(mu["transformer"]["blocks"]["blocks"]["mlp"]["fc1"]["kernel"]).max()) > 0
    assert float(np.abs(mu["encoder"]["patch_embed"]["kernel"]).max()) > 0


def test_metrics_report_each_groups_lr_during_the_freeze(frozen_run):
    _, _, ms = frozen_run
    m = ms[0]
    assert float(m["lr/vlm"]) == 0.0 and float(m["lr/core"]) == 0.0
    assert float(m["lr/soft_prompts"]) == pytest.approx(5e-3)
    assert float(m["lr/action_heads"]) == pytest.approx(1e-2)
    assert np.isfinite(m["grad_norm"]) and m["grad_norm"] > 0


@pytest.mark.parametrize("scale", [0.01, 100.0])
def test_clip_scales_by_torch_clip_grad_norm_coefficient(scale):
    """g · min(1, max_norm / (‖g‖ + 1e-6)) over all leaves together, as torch.nn.utils.clip_grad_norm_."""
    rng = np.random.default_rng(0)
    grads = {
        "a": scale * rng.normal(size=(3, 4)).astype(np.float32),
        "b": scale * rng.normal(size=5).astype(np.float32),
    }
    clipped, _ = optimizer.clip_by_global_norm(1.0).update(jax.tree.map(jnp.asarray, grads), optax.EmptyState())
    norm = np.sqrt(sum(np.sum(g.astype(np.float64) ** 2) for g in grads.values()))
    coef = min(1.0, 1.0 / (norm + 1e-6))
    for k in grads:
        np.testing.assert_allclose(clipped[k], grads[k] * coef, rtol=1e-6)
    total = np.sqrt(sum(np.sum(np.asarray(v, np.float64) ** 2) for v in clipped.values()))
    assert total <= 1.0 + 1e-6 and (scale < 1 or abs(total - 1.0) < 1e-5)


def _norm_tree():
    rng = np.random.default_rng(0)
    return {
        "big": rng.normal(size=(64, 1100)).astype(np.float32),  # 275 KB: over the threshold, alone
        "bias": rng.normal(size=16).astype(np.float32),
        "scale": rng.normal(size=(8, 4)).astype(jnp.bfloat16),
        "table": rng.normal(size=(8, 8)).astype(np.float32),  # small but sharded below
    }


def _reductions(jaxpr) -> tuple[int, list[int]]:
    eqns = jaxpr.jaxpr.eqns
    sums = sum(e.primitive.name == "reduce_sum" for e in eqns)
    concats = [len(e.invars) for e in eqns if e.primitive.name == "concatenate"]
    return sums, concats


def test_global_norm_sums_the_small_replicated_leaves_in_one_pass():
    """Equal to the float64 norm either way; with shardings, the small replicated leaves are one concatenated sum
    (a sharded one and a large one are summed alone), without them every leaf is its own sum (optax's form)."""
    tree = _norm_tree()
    want = np.sqrt(sum(np.sum(np.asarray(x, np.float64) ** 2) for x in tree.values()))
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:8]).reshape(8), ("fsdp",))
    rep = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    shardings = {
        "big": jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("fsdp")),
        "bias": rep,
        "scale": rep,
        "table": jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("fsdp")),
    }
    placed = jax.device_put(tree, shardings)
    with_sh = jax.jit(lambda t: optimizer.global_norm(t, shardings))
    without = jax.jit(optimizer.global_norm)
    np.testing.assert_allclose(float(with_sh(placed)), want, rtol=1e-6)
    np.testing.assert_allclose(float(without(placed)), want, rtol=1e-6)
    np.testing.assert_allclose(float(optax.tree.norm(tree)), want, rtol=1e-6)
    assert _reductions(jax.make_jaxpr(lambda t: optimizer.global_norm(t, shardings))(placed)) == (3, [2])
    assert _reductions(jax.make_jaxpr(optimizer.global_norm)(placed)) == (4, [])


def _collectives(s) -> dict[str, int]:
    import re

    txt = step.compile_train_step(s, 8).as_text()
    op = r"(all-gather|all-reduce|reduce-scatter|all-to-all|collective-permute)"
    kinds = re.findall(rf"^\s*(?:ROOT )?%\S+ = .*? {op}(?:-start)?\(", txt, re.M)
    return {k: kinds.count(k) for k in set(kinds)}


@pytest.mark.slow  # two compiles on 8 devices
def test_the_one_pass_norm_adds_no_collectives_to_a_sharded_step(monkeypatch):
    """On data 2 × fsdp 2 × tensor 2, leaves under 4 KB replicated and the others sharded, the train step with the
    one-pass norms runs no more collectives than with every leaf summed alone. Left to choose the concatenated
    leaves' shardings, GSPMD re-sharded the gradients: 70 → 321 collectives here, 104 → 878 all-gathers at
    shape a."""
    s = make_setup(micro_config(), (2, 2, 2), min_bytes=4096)
    ours = _collectives(s)
    per_leaf = optimizer.global_norm
    monkeypatch.setattr(optimizer, "global_norm", lambda tree, shardings=None, **kw: per_leaf(tree, **kw))
    monkeypatch.setattr(step, "train_step", lambda *a, _f=step.train_step, **k: _f(*a, **k))  # a fresh trace
    alone = _collectives(s)
    assert sum(alone.values()) > 0
    for kind, n in ours.items():
        assert n <= alone.get(kind, 0), (kind, ours, alone)
