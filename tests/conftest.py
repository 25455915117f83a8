"""Shared pytest set-up: one vectorised Mitsuba variant for the whole session and the fixtures
more than one test file uses (the ``slow`` marker is declared in pyproject.toml). Plain helpers are in ``helpers`` and
``render_stats``.
"""

from __future__ import annotations

import mitsuba as mi
import pytest

import pm_medium

# Before the test modules import them: pytest rewrites the asserts in the shared helpers too.
pytest.register_assert_rewrite("helpers", "render_stats")

VARIANT = "llvm_ad_rgb"


@pytest.fixture(scope="session", autouse=True)
def mitsuba_variant():
    """Select ``llvm_ad_rgb`` once; tests that switch variants restore it themselves."""
    mi.set_variant(VARIANT)
    yield VARIANT


@pytest.fixture(scope="module")
def registered(mitsuba_variant):
    """The plugins registered for the session's variant, once per module that asks for them
    (``pytestmark = pytest.mark.usefixtures("registered")``)."""
    pm_medium.register()


@pytest.fixture(scope="module")
def gas():
    """The density and medium tests' gas: 1500 particles in four blobs."""
    from helpers import blobs  # here, not at the top: after register_assert_rewrite

    return blobs(1234, 1500)
