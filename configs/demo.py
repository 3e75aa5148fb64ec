"""The embedded default: a small model on the generated synthetic dataset, on CPU, in a few minutes.

    python -m xvla_jax.train --config configs/demo.py --workdir /tmp/demo
    python -m xvla_jax.eval --workdir /tmp/demo --json

The dataset (3 embodiments, ~36 episodes each) is written to `<workdir>/synthetic` (`synthetic.dir`) on first use. Variants:
`configs/demo.py:steps=1500` (longer), `configs/demo.py:fake` (random batches, no dataset).
"""

from __future__ import annotations

import ml_collections

from xvla_jax import config_defaults


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    # residual: predicting the offset from the current pose (zero-initialized head) is what beats holding the pose
    # within 600 steps (l1 0.0396 vs hold 0.0501; plain 0.0746). An EMA (ema=0.99) measured the same (0.0397).
    arg = config_defaults.parse_arg(arg, steps=600, fake=False, variant="tiny", residual=True, ema=0.0)
    c = config_defaults.base_config()
    c.model = config_defaults.demo_model(arg.variant, residual_proprio=arg.residual)
    c.ema.decay = arg.ema
    c.batch_size = 16
    c.num_steps = arg.steps
    c.optimizer.lr = 1e-3
    c.optimizer.learning_coef = 1.0
    c.optimizer.warmup_steps = 20
    c.optimizer.use_cosine_decay = True
    c.synthetic = config_defaults.demo_synthetic()  # relative dir: <workdir>/synthetic
    c.data.frames_per_episode = 8
    c.data.shuffle_window = 256
    c.data.color_jitter = False
    c.fake_data = arg.fake
    c.log_every = 10
    c.checkpoint.every = 150
    c.eval = config_defaults.demo_eval()
    c.lock()
    return c
