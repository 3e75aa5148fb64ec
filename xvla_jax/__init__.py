"""xvla_jax: X-VLA in JAX/Flax NNX.

No JAX operation runs at import time (tests set the fake-device flags before the first op). The one import-time
action: `python -m xvla_jax.<command>` switches onto mimalloc here, before the command's imports
(`allocator.use_mimalloc_for_commands`).
"""

from xvla_jax import allocator as _allocator

__version__ = "0.1.0"

_allocator.use_mimalloc_for_commands()
