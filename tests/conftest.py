"""Shared pytest fixtures: one vectorised Mitsuba variant for the whole session."""
from __future__ import annotations

import mitsuba as mi
import pytest

VARIANT = "llvm_ad_rgb"


@pytest.fixture(scope="session", autouse=True)
def mitsuba_variant():
    """Select ``llvm_ad_rgb`` once; tests that switch variants restore it themselves."""
    mi.set_variant(VARIANT)
    yield VARIANT
