"""Protocols: spec (the TOML files), plan (points, envelope, inventory), runner."""
