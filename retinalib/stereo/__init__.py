"""Dense stereo after Koch (1995): correlation + dynamic programming, sub-pixel affine matching, evaluation."""
