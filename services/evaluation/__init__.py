"""Evaluation: score planned inspection paths against the true surface of a simulated scene.

`score` holds the plain functions (optical-axis errors, coverage); no bus keys of its own.
"""
