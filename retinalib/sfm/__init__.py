"""Structure from motion in the affine space: distortion, factorization, bundle adjustment, upgrade."""
