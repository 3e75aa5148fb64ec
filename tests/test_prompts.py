"""Prompt retrieval: common-random-number scoring, the new domain's data config, and the fine-tuning init."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from xvla_jax import prompts

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def test_score_uses_the_same_draws_for_every_candidate():
    import jax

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


def test_new_domain_config_uses_the_pretrained_processing(tmp_path):
    dom = {
        "name": "new",
        "tfds_name": "new",
        "data_dir": str(tmp_path),
        "domain_id": 3,
        "format": "lerobot",
        "main_camera": "observation.images.top",
        "split": "train",
    }
    other = dict(dom, name="other", domain_id=2)
    (tmp_path / "data_config.json").write_text(json.dumps({"domains": [dom, other], "tokenizer_path": "/new/tok"}))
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
    from configs import finetune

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
