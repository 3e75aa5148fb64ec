"""The action modes the model and the data pipeline understand, and the aligned action width.

`ee6d`: the 20-d two-arm end-effector layout (`actions.ee6d`), X-VLA's default loss and input handling.
`auto`: a domain's raw action dims zero-padded to the aligned width, MSE on the real dims only.
"""

from __future__ import annotations

from xvla_jax.actions import ee6d as _ee6d

ACTION_MODES = ("ee6d", "auto")
MAX_ACTION_DIM = _ee6d.DIM  # every mode pads to the ee6d width
