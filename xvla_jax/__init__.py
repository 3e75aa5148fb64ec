"""xvla_jax: X-VLA in JAX/Flax NNX.

No JAX operation runs at import time (tests set the fake-device flags before the first op).
"""

__version__ = "0.1.0"
