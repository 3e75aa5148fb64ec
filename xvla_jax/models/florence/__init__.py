"""Florence-2 encoder side (DaViT vision tower + BART encoder) in Flax NNX; see encoder.py."""
