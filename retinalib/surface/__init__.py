"""Surface approximation (sphere, ellipsoid) and curvature."""
