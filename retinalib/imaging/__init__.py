"""Fundus image front end: vessels, bifurcations, registration, correspondences."""
