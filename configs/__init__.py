"""Packaged default configuration files (TOML), read by :mod:`teleonudge.models.config`."""
