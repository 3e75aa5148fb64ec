"""The data side of a training run: the resolved `DataConfig`, its iterators, and the skipped-data reports.

    dcfg = data_setup.resolve(exp.data, exp.model, exp.seed, workdir)     # None with fake data
    it = data_setup.train_iterator(exp.data, exp.model, dcfg, local_batch, num_shards, seed=exp.seed)
    batches = data_setup.eval_iterator(exp.eval, exp.model, dcfg, local_batch, seed=exp.seed)

`resolve` generates the synthetic dataset when configured, takes the user's `domains_json`, builds a word-level
tokenizer when none is named, and checks that every token id fits the model's embedding; the model's input sizes
come from the model config (`DataSource.resolve_fields`).
"""

from __future__ import annotations

import json
import os

import jax

from xvla_jax import checkpoint as _checkpoint
from xvla_jax import distributed as _distributed
from xvla_jax.data import config as _data_config
from xvla_jax.data import pipeline as _pipeline
from xvla_jax.data import sharded as _sharded
from xvla_jax.data import skips as _skips
from xvla_jax.data import synthetic as _synthetic
from xvla_jax.data import tokenizer as _tokenizer
from xvla_jax.models import config as _model_config
from xvla_jax.training import experiment as _experiment
from xvla_jax.training import fake_data as _fake_data

EVAL_SEED_OFFSET = 10_000  # fake eval batches: another stream than the training batches


def resolve(
    ds: _experiment.DataSource, mcfg: _model_config.XVLAConfig, seed: int, workdir: str = "."
) -> _data_config.DataConfig | None:
    """The resolved `DataConfig` (None with fake data); generates the synthetic dataset when configured."""
    if ds.fake:
        return None
    d = ds.resolve_fields(mcfg, seed)
    syn_dir = ds.synthetic.dir
    own = domains_from_json(ds.domains_json)
    if own is not None:  # the user's datasets from the command line replace the config's (and the synthetic set)
        d["domains"] = own["domains"]
        d["tokenizer_path"] = d.get("tokenizer_path") or own.get("tokenizer_path", "")
        syn_dir = ""
    if syn_dir:
        syn_dir = os.path.join(workdir, syn_dir)  # a relative dir lives in the workdir
        path = os.path.join(syn_dir, "data_config.json")
        if not os.path.exists(path):
            if _distributed.is_main_process():
                _distributed.say(
                    f"writing the synthetic dataset to {syn_dir} ({ds.synthetic.episodes} episodes per domain)"
                )
                _synthetic.write_synthetic(
                    syn_dir, episodes_per_domain=ds.synthetic.episodes, image_size=ds.synthetic.image_size
                )
            _distributed.barrier("synthetic")
        with open(path) as f:
            gen = json.load(f)
        d["domains"] = d.get("domains") or gen["domains"]
        d["tokenizer_path"] = d.get("tokenizer_path") or gen["tokenizer_path"]
    if not d.get("domains"):
        raise ValueError(
            "config.data.domains is empty: list DomainSpec dicts, set config.synthetic.dir, or set "
            "config.fake_data=True"
        )
    dcfg = _data_config.DataConfig.from_dict(d)
    if not dcfg.tokenizer_path:
        dcfg = dcfg.replace(tokenizer_path=auto_tokenizer(dcfg, workdir))
    check_vocab(dcfg.tokenizer_path, mcfg)
    return dcfg


def auto_tokenizer(dcfg: _data_config.DataConfig, workdir: str) -> str:
    """No tokenizer named: a word-level one built from the datasets' instructions, kept in `<workdir>/auto_tokenizer`."""
    out = os.path.join(workdir, "auto_tokenizer")
    if _distributed.is_main_process():
        path, n = _tokenizer.build_from_datasets(dcfg, out)
        _distributed.say(
            f"tokenizer: none named (data.tokenizer_path); using a word-level tokenizer of the datasets' "
            f"instructions ({n} tokens), stored in {path}"
        )
    _distributed.barrier("auto_tokenizer")
    return out


def check_vocab(tokenizer_path: str, mcfg: _model_config.XVLAConfig) -> None:
    """Every id the tokenizer can emit must index the model's token embedding (an id past it trains on NaN)."""
    have, rows = _tokenizer.load(tokenizer_path, mcfg.text_len).vocab_size, _fake_data.vocab_size(mcfg)
    if rows is not None and have > rows:
        raise ValueError(
            f"tokenizer {tokenizer_path} has {have} tokens but the model's token embedding has {rows} "
            f"rows (model.encoder vocab_size); ids >= {rows} would be out of range: use a larger "
            f"vocab_size or a smaller tokenizer"
        )


def domains_from_json(text: str) -> dict | None:
    """`config.data.domains_json`: a JSON list of DomainSpec dicts, or `{"domains": [...], "tokenizer_path": ...}`
    (the shape of a `data_config.json`), inline or as a path to a .json file; None when empty."""
    text = (text or "").strip()
    if not text:
        return None
    where = "config.data.domains_json"
    if not text.startswith(("[", "{")):
        if not os.path.isfile(text):
            raise FileNotFoundError(f"{where}={text!r}: neither inline JSON (starting with [ or {{) nor a file")
        where = f"{where} file {text}"
        with open(text) as f:
            text = f.read()
    try:
        value = json.loads(text)
    except ValueError as e:
        raise ValueError(f"{where}: not valid JSON ({e})") from None
    if isinstance(value, list):
        value = {"domains": value}
    if not isinstance(value, dict) or not isinstance(value.get("domains"), list) or not value["domains"]:
        raise ValueError(
            f"{where}: expected a non-empty list of DomainSpec dicts (name, tfds_name, data_dir, "
            f'domain_id, standardize, ...) or an object with such a "domains" list'
        )
    if not all(isinstance(x, dict) for x in value["domains"]):
        raise ValueError(f"{where}: every entry of the domains list must be a JSON object (a DomainSpec dict)")
    return value


def describe_mixture(dcfg: _data_config.DataConfig) -> str:
    w = _pipeline.mixture_weights(dcfg)
    return "data mixture: " + ", ".join(f"{d.name} (id {d.domain_id}) {w[d.name]:.3f}" for d in dcfg.domains)


# ----------------------------------------------------------------------------------------------- iterators
def train_iterator(
    ds: _experiment.DataSource,
    mcfg: _model_config.XVLAConfig,
    dcfg: _data_config.DataConfig | None,
    local_batch: int,
    num_shards: int = 1,
    *,
    seed: int,
):
    if dcfg is None:
        return _fake_data.FakeIterator(
            mcfg, local_batch, seed=seed, process_index=jax.process_index(), process_count=jax.process_count()
        )
    global_batch = local_batch * jax.process_count()
    if global_batch % num_shards:
        raise ValueError(f"batch_size={global_batch} is not divisible by data.num_shards={num_shards}")

    def shard(s: int, n: int):
        return _pipeline.make_train_iterator(
            dcfg, batch_size=global_batch // n, process_index=s, process_count=n, prefetch=ds.prefetch
        )

    return _sharded.ShardedIterator(
        shard, num_shards=num_shards, process_index=jax.process_index(), process_count=jax.process_count()
    )


def data_num_shards(num_shards: int, mgr: _checkpoint.Manager) -> int:
    """`config.data.num_shards`; 0 = the resumed checkpoint's value, else the process count."""
    if num_shards > 0:
        return num_shards
    for step in sorted(mgr.all_steps(), reverse=True):  # newest readable: a damaged latest step is skipped
        try:
            saved = mgr.data_state(step)
        except _checkpoint.CheckpointDamagedError:
            continue
        if saved and saved.get("kind") == "sharded":
            return int(saved["num_shards"])
        break
    return jax.process_count()


def eval_iterator(
    ev: _experiment.EvalConfig,
    mcfg: _model_config.XVLAConfig,
    dcfg: _data_config.DataConfig | None,
    local_batch: int,
    *,
    seed: int,
):
    """The held-out batches of one evaluation (fake data: a fixed list of random batches)."""
    if dcfg is None:
        it = _fake_data.FakeIterator(
            mcfg,
            local_batch,
            seed=seed + EVAL_SEED_OFFSET,
            process_index=jax.process_index(),
            process_count=jax.process_count(),
        )
        return [next(it) for _ in range(ev.num_batches)]
    return _pipeline.make_eval_iterator(
        dcfg,
        batch_size=local_batch,
        max_batches=ev.num_batches,
        process_index=jax.process_index(),
        process_count=jax.process_count(),
        frames_per_episode=ev.frames_per_episode,
        drop_remainder=False,
    )


def probe_eval_data(ev: _experiment.EvalConfig, mcfg, dcfg, local_batch: int, *, seed: int) -> None:
    """Fails at start-up, not at the first evaluation hours later, when there is nothing to evaluate."""
    it = eval_iterator(ev, mcfg, dcfg, local_batch, seed=seed)
    try:
        next(iter(it))
    except StopIteration:
        raise ValueError(
            "eval: no held-out samples (every held-out episode was skipped or has no moving frames, "
            "or there are none); give the domains held-out episodes (eval_fraction / eval_split) or "
            "set eval.num_batches=0"
        ) from None
    finally:
        if hasattr(it, "close"):
            it.close()


def domain_names(mcfg: _model_config.XVLAConfig, dcfg: _data_config.DataConfig | None) -> dict[int, str]:
    if dcfg is None:
        return {i: f"domain_{i}" for i in range(mcfg.transformer.num_domains)}
    return {d.domain_id: d.name for d in dcfg.domains}


# ----------------------------------------------------------------------------------------------- skipped data
def startup_skips(sk: _experiment.SkipsConfig, dcfg: _data_config.DataConfig | None) -> dict | None:
    """Skip totals of a first pass over each dataset (`data/skips.py`), printed; loud past skips.max_share."""
    _skips.COUNTS.reset()  # the running counts of this run (one process may run main several times)
    n = sk.scan_episodes
    if dcfg is None or n == 0 or not _distributed.is_main_process():
        return None
    report = _skips.scan(dcfg, n)
    for line in _skips.lines(report, "start-up scan of " + (f"the first {n} episodes" if n > 0 else "all episodes")):
        _distributed.say(line)
    for line in _skips.warnings(report, sk.max_share):
        _distributed.say(line)
    return report


def report_running_skips(dcfg: _data_config.DataConfig | None, watch: _skips.Watch, step: int) -> dict | None:
    """This process's skip totals so far: printed at each save (with new loud warnings), kept in the meta."""
    if dcfg is None:
        return None
    report = _skips.COUNTS.report()
    for line in [_skips.line(report, f"read so far, step {step}")] + watch.new_warnings(report):
        _distributed.say(line)
    return report
