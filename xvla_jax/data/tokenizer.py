"""Instruction tokenizer loaded from a local path (no hub), fixed-length ids (X-VLA pads to 50).

`path` is a `tokenizer.json` file, a directory holding one, or a directory with BART's `vocab.json` +
`merges.txt` (byte-level BPE). Ids are padded with the pad id (`<pad>`, else `[PAD]`, else 0 unless given)
and truncated to `text_len`; no attention mask (as X-VLA).
"""

from __future__ import annotations

import functools
import os

import numpy as np

from xvla_jax.data import readers as _readers
from xvla_jax.data import rlds as _rlds

_PAD_TOKENS = ("<pad>", "[PAD]", "<|pad|>")


class Tokenizer:
    """Wraps a `tokenizers.Tokenizer`: `encode(text) -> int32 [text_len]`."""

    def __init__(self, path: str, text_len: int = 50, pad_id: int | None = None):
        import tokenizers

        self.path = path
        self.text_len = text_len
        tj = path if os.path.isfile(path) else os.path.join(path, "tokenizer.json")
        vocab, merges = os.path.join(path, "vocab.json"), os.path.join(path, "merges.txt")
        if os.path.isfile(tj):
            self._tok = tokenizers.Tokenizer.from_file(tj)
        elif os.path.isfile(vocab) and os.path.isfile(merges):
            from tokenizers import decoders, models, pre_tokenizers, processors

            tok = tokenizers.Tokenizer(models.BPE.from_file(vocab, merges))
            tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
            tok.decoder = decoders.ByteLevel()
            bos, eos = tok.token_to_id("<s>"), tok.token_to_id("</s>")
            if bos is not None and eos is not None:  # BART wraps every sequence in <s> ... </s>
                tok.post_processor = processors.RobertaProcessing(("</s>", eos), ("<s>", bos))
            self._tok = tok
        else:
            raise FileNotFoundError(
                f"tokenizer path {path!r}: expected a tokenizer.json file, a directory with "
                f"tokenizer.json, or a directory with vocab.json + merges.txt"
            )
        self._tok.no_padding()
        # Truncate like HF `BartTokenizer(truncation=True, max_length=text_len)`: the text is cut and the
        # post-processor's specials (`<s> ... </s>`) are kept, so a long instruction still ends in `</s>`.
        self._tok.enable_truncation(text_len)
        if pad_id is None:
            pad_id = next((self._tok.token_to_id(t) for t in _PAD_TOKENS if self._tok.token_to_id(t) is not None), 0)
        self.pad_id = int(pad_id)

    @property
    def vocab_size(self) -> int:
        return self._tok.get_vocab_size()

    def encode(self, text: str | bytes) -> np.ndarray:
        if isinstance(text, bytes):
            text = text.decode("utf-8")
        ids = self._tok.encode(text).ids[: self.text_len]  # (already truncated; slice guards odd processors)
        out = np.full((self.text_len,), self.pad_id, np.int32)
        out[: len(ids)] = ids
        return out

    def encode_batch(self, texts) -> np.ndarray:
        return np.stack([self.encode(t) for t in texts]) if len(texts) else np.zeros((0, self.text_len), np.int32)


@functools.lru_cache(maxsize=8)
def load(path: str, text_len: int = 50) -> Tokenizer:
    """Cached per process (pipeline workers each load their own)."""
    return Tokenizer(path, text_len)


def train_word_level(texts, out_dir: str, *, extra_tokens=()) -> str:
    """Trains a tiny WordLevel tokenizer on `texts` and writes `out_dir/tokenizer.json` (tests, synthetic data)."""
    import tokenizers
    from tokenizers import models, pre_tokenizers, trainers

    tok = tokenizers.Tokenizer(models.WordLevel(unk_token="<unk>"))
    tok.normalizer = tokenizers.normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    trainer = trainers.WordLevelTrainer(special_tokens=["<pad>", "<unk>", "<s>", "</s>", *extra_tokens])
    tok.train_from_iterator(list(texts), trainer)
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, "tokenizer.json")
    tok.save(path)
    return path


def instructions(cfg) -> list[str]:
    """Distinct instructions of every domain's training and held-out episodes (images are not decoded)."""

    texts: set[str] = set()
    for spec in cfg.domains:
        for split in dict.fromkeys([spec.split, spec.eval_split or spec.split]):
            reader = _readers.open_reader(spec, split)
            for i in range(len(reader)):
                try:
                    texts.add(reader.read(i, with_images=False).text)
                except _rlds.BadEpisode:
                    continue
    return sorted(texts)


def build_from_datasets(cfg, out_dir: str) -> tuple[str, int]:
    """A word-level tokenizer of the datasets' instructions in `out_dir` (reused when present) -> (path, vocab size).

    For configs that name no tokenizer (offline, no pretrained one): every word of every instruction gets an id,
    so no instruction maps to `<unk>`.
    """
    path = os.path.join(out_dir, "tokenizer.json")
    if not os.path.isfile(path):
        texts = instructions(cfg)
        if not any(t.strip() for t in texts):
            raise ValueError(
                "data.tokenizer_path is empty and the datasets have no instructions to build a "
                "tokenizer from; name a tokenizer (tokenizer.json or BART vocab.json + merges.txt)"
            )
        train_word_level(texts, out_dir)
    return path, Tokenizer(path).vocab_size
