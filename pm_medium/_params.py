"""Typed reads of a plugin's ``mi.Properties``, with errors that name the plugin, the parameter
and the value (shared by the medium and the integrator)."""

from __future__ import annotations

import math

import numpy as np


class Params:
    """``props`` of plugin ``plugin``; every failed read raises ``ValueError``."""

    def __init__(self, plugin: str, props):
        self.props = props
        self.keys = set(props.keys())
        pid = props.id() if hasattr(props, "id") and props.id() else ""
        self.where = f"{plugin} '{pid}'" if pid else plugin

    def __contains__(self, name):
        return name in self.keys

    def fail(self, name, value, why):
        raise ValueError(f"{self.where}: parameter '{name}' = {value!r} {why}")

    def number(self, name, default):
        """A float (ints accepted), or ``default`` when absent."""
        if name not in self.keys:
            return default
        v = self.props[name]
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            self.fail(name, v, "must be a number")
        return float(v)

    def positive(self, name, default, zero_ok=False, hint=""):
        """A finite float > 0 (>= 0 if ``zero_ok``), or ``default`` when absent (not checked)."""
        v = self.number(name, default)
        if v is not None and not ((v >= 0 if zero_ok else v > 0) and math.isfinite(v)):
            self.fail(name, v, f"must be finite and {'>=' if zero_ok else '>'} 0{hint}")
        return v

    def integer(self, name, default):
        """An int, or ``default`` when absent."""
        if name not in self.keys:
            return default
        v = self.props[name]
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            self.fail(name, v, "must be an integer")
        return int(v)

    def flag(self, name, default: bool) -> bool:
        """A bool, or ``default`` when absent."""
        return bool(self.props[name]) if name in self.keys else default

    def choice(self, name, default: str, allowed) -> str:
        """One of the strings ``allowed``, or ``default`` when absent."""
        v = str(self.props[name]) if name in self.keys else default
        if v not in allowed:
            self.fail(name, v, f"is not one of {', '.join(allowed)}")
        return v
