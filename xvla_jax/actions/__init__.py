"""Action-space utilities: rotations <-> Rotate6D (`rot6d`) and the aligned ee6d layout (`ee6d`)."""
