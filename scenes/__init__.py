"""Scenes shipped with warpmask (TOML data, loaded by :mod:`warpmask.io.scene`)."""
