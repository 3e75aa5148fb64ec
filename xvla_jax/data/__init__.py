"""Input side: RLDS (array_record) episodes -> aligned, resampled, mixed and shuffled `Batch`es on Grain.

Modules (import them, not names):
  config       DomainSpec / DataConfig (frozen, `from_dict` rejects unknown keys), named MIXTURES
  standardize  registry: raw pose/action fields -> aligned 20-d ee6d (or zero-padded `auto`)
  resample     X-VLA's temporal resampling (31 points over qdur; docs/data.md), static-frame skip
  rlds         TFDS array_record reader with validation and clear errors
  samples      per-element transforms: frame sample, decode/resize/jitter, collate -> Batch; serving inputs
  images       bicubic resize + ColorJitter (PIL);  tokenizer  fixed-length ids from a local tokenizer
  normalize    optional per-domain normalization;  stats  cached per-domain stats (`python -m ...stats`)
  shuffle      checkpointable window shuffle;  pipeline  make_train_iterator / make_eval_iterator
  synthetic    demo/test dataset writer (`python -m xvla_jax.data.synthetic --out DIR`)
  convert      tfrecord RLDS -> array_record (`python -m xvla_jax.data.convert`)
No module here imports jax at import time except through `xvla_jax.batch` (no JAX op runs).
"""
