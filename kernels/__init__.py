"""Warp device code of warpmask (installed as ``warpmask.kernels``).

Only kernels and ``wp.func`` helpers live here; the host code that launches them is in ``warpmask``.
"""
