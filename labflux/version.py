"""The version of labflux (one place; the package, the manifest and the report read it)."""

__version__ = "0.1.0"
