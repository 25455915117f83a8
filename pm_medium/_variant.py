"""Plugin classes are made per Mitsuba variant, since their base classes (``mi.Medium``,
``mi.SamplingIntegrator``) differ between variants; each is made once."""

from __future__ import annotations

import functools

import mitsuba as mi


def per_variant(make):
    """Decorate ``make() -> class`` so that it runs once per variant and returns that variant's
    class afterwards."""
    made: dict[str, type] = {}

    @functools.wraps(make)
    def get():
        variant = mi.variant()
        if variant not in made:
            made[variant] = make()
        return made[variant]

    return get
