"""Synthetic ETDRS scenes with ground truth."""
