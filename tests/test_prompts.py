"""Prompt retrieval: common-random-number scoring, the new domain's data config, and the fine-tuning init."""

from __future__ import annotations

import json
import types
from pathlib import Path

import jax
import numpy as np
import pytest
from flax import nnx
from training_fixtures import micro_config

from configs import finetune
from xvla_jax import loading, prompts
from xvla_jax.data import lerobot_writer, tokenizer
from xvla_jax.models import xvla


def test_score_uses_the_same_draws_for_every_candidate():
    seen = {}

    def loss(batch, domain_id, key):  # a loss whose draw-to-draw noise dwarfs the domain differences
        noise = float(jax.random.normal(key)) * 10.0
        seen.setdefault(domain_id, []).append(noise)
        return (domain_id - 2) ** 2 * 0.01 + noise + batch

    res = prompts.score(loss, [0.0, 1.0, 2.0], {"a": 0, "b": 1, "c": 2, "d": 3}, seeds=3)
    assert seen[0] == seen[1] == seen[2] == seen[3] and len(seen[0]) == 9
    base = res["c"]
    np.testing.assert_allclose([res["a"] - base, res["b"] - base, res["d"] - base], [0.04, 0.01, 0.01], atol=1e-9)
    assert min(res, key=res.get) == "c"


def _meta():
    return {
        "model": {"image_size": 32, "num_views": 3, "text_len": 16},
        "data": {"chunk_len": 30, "tokenizer_path": "/pre/tok"},
        "tokenizer": "tokenizer",
        "domains": {"synth_quat": {"domain_id": 0}},
    }


def _lerobot_domain(data_dir: Path, **fields) -> dict:
    """The new LeRobot domain "new" (id 3) of the retrieval tests, with `fields` added."""
    return {
        "name": "new",
        "tfds_name": "new",
        "data_dir": str(data_dir),
        "domain_id": 3,
        "format": "lerobot",
        "main_camera": "observation.images.top",
        **fields,
    }


def _write_data_config(data_dir: Path, domains: list[dict], tokenizer_path: str) -> None:
    (data_dir / "data_config.json").write_text(json.dumps({"domains": domains, "tokenizer_path": tokenizer_path}))


def test_new_domain_config_uses_the_pretrained_processing(tmp_path):
    dom = _lerobot_domain(tmp_path, split="train")
    _write_data_config(tmp_path, [dom, dict(dom, name="other", domain_id=2)], "/new/tok")
    data = prompts.load_data_config(str(tmp_path))
    with pytest.raises(ValueError, match=r"2 domains \['new', 'other'\]; pick one with --domain"):
        prompts.new_domain_config(data, _meta(), "/pre")
    with pytest.raises(KeyError, match="--domain 'nope' is not in the data config"):
        prompts.new_domain_config(data, _meta(), "/pre", "nope")
    cfg = prompts.new_domain_config(data, _meta(), "/pre", "new")
    (spec,) = cfg.domains
    assert (spec.name, spec.domain_id, spec.format, spec.eval_split) == ("new", 3, "lerobot", "train")
    assert (cfg.image_size, cfg.num_views, cfg.text_len, cfg.tokenizer_path) == (32, 3, 16, "/pre/tokenizer")
    assert not cfg.color_jitter
    with pytest.raises(FileNotFoundError, match="no data config"):
        prompts.load_data_config(str(tmp_path / "missing"))


def _retrieval(tmp_path, **kw) -> str:
    res = {
        "init_workdir": str(tmp_path / "pre"),
        "init_step": 600,
        "new_domain": {"name": "new", "domain_id": 3},
        "ranking": [{"domain": "synth_euler", "domain_id": 1, "loss": 0.1}],
        "best": {"domain": "synth_euler", "domain_id": 1, "loss": 0.1},
        "copy_domains": {"3": 1},
    }
    res.update(kw)
    path = tmp_path / "retrieval.json"
    path.write_text(json.dumps({k: v for k, v in res.items() if v is not None}))
    return str(path)


def test_finetune_config_init_from_retrieved(tmp_path):
    path = _retrieval(tmp_path)
    c = finetune.get_config(f"demo,init_from=retrieved,retrieval={path}")
    assert c.init.workdir == str(tmp_path / "pre") and c.init.step == 600
    assert dict(c.init.copy_domains) == {"3": 1} and list(c.init.fresh_domains) == []
    with pytest.raises(ValueError, match="init=.* but the retrieval .* ranked"):
        finetune.get_config(f"demo,init=/elsewhere,init_from=retrieved,retrieval={path}")
    with pytest.raises(ValueError, match="needs retrieval=PATH"):
        finetune.get_config("demo,init_from=retrieved")
    with pytest.raises(ValueError, match="init_from='best'; expected 'retrieved'"):
        finetune.get_config("demo,init_from=best")
    with pytest.raises(ValueError, match=r"lacks \['copy_domains'\]"):
        finetune.get_config(f"demo,init_from=retrieved,retrieval={_retrieval(tmp_path, copy_domains=None)}")


def test_format_table_lists_the_ranking():
    res = {
        "new_domain": {"name": "new", "domain_id": 3},
        "shots": {"samples": 64, "seeds": 4},
        "path": "/r.json",
        "ranking": [
            {"domain": "b", "domain_id": 1, "loss": 0.5},
            {"domain": prompts.FRESH, "domain_id": 3, "loss": 0.9},
        ],
        "best": {"domain": "b", "domain_id": 1, "loss": 0.5},
    }
    text = prompts.format_table(res)
    assert "1    b" in text and "2    (fresh row)" in text and "retrieval=/r.json" in text


@pytest.mark.slow  # ~20 s on 2 shared cores: compiles the micro model's loss
def test_retrieve_end_to_end_on_lerobot_shots(tmp_path, monkeypatch):
    """retrieve() glue on a micro model and a LeRobot dataset: every row scored on the same shots, JSON written."""
    rng = np.random.default_rng(0)
    eps = []
    for _ in range(3):
        T = 12
        act = np.concatenate([np.cumsum(rng.normal(0, 0.02, (T, 3)), 0), np.tile([np.pi, 0, 0, 1], (T, 1))], 1)
        eps.append(
            {
                "action": act.astype(np.float32),
                "observation.images.top": rng.integers(0, 255, (T, 64, 64, 3), dtype=np.uint8),
                "task": "pick up the cube",
            }
        )
    lerobot_writer.write_dataset(str(tmp_path / "new"), eps, version="v3.0", codec="libx264")
    tokenizer.train_word_level(["pick up the cube"], str(tmp_path / "tok"))
    dom = _lerobot_domain(tmp_path, standardize="ee_euler", qdur=0.2)
    _write_data_config(tmp_path, [dom], str(tmp_path / "tok"))
    cfg = micro_config()
    with nnx.use_eager_sharding(False):
        model = xvla.XVLA(cfg, rngs=nnx.Rngs(0))
    meta = {
        "model": cfg.to_dict(),
        "step": 7,
        "tokenizer": str(tmp_path / "tok"),
        "data": {"chunk_len": 30},
        "domains": {"a": {"domain_id": 0}, "b": {"domain_id": 1}, "c": {"domain_id": 2}},
    }
    restored = types.SimpleNamespace(model=lambda: model, meta=meta)
    monkeypatch.setattr(loading, "load", lambda workdir, step: restored)
    res = prompts.retrieve(
        str(tmp_path / "pre"), str(tmp_path), shots=2, frames=4, seeds=2, out=str(tmp_path / "r.json")
    )
    losses = [r["loss"] for r in res["ranking"]]
    assert [r["domain"] for r in res["ranking"]] and sorted(losses) == losses and len(set(losses)) == 4
    assert {r["domain"] for r in res["ranking"]} == {"a", "b", "c", prompts.FRESH}
    assert res["shots"] == {"batches": 2, "samples": 8, "seeds": 2} and res["init_step"] == 7
    assert res["copy_domains"] == {"3": res["best"]["domain_id"]} and res["best"]["domain"] != prompts.FRESH
    with open(tmp_path / "r.json") as f:
        assert json.load(f)["ranking"] == res["ranking"]
