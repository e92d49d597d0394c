"""The optional extras some tests need: without one a test skips and names it; .ci/run makes that a failure.

``require("marl")`` at the top of a test (or of a module, for a whole file) imports the extra's modules and
returns the first one asked for; when one is missing the test is skipped with the reason
``needs the marl extra: pip install -e ".[marl]"``. With ``INTERSECTION_REQUIRE_EXTRAS=1`` in the environment
(.ci/run sets it, having installed every extra) the test fails instead, so that CI never passes by skipping.
"""

from __future__ import annotations

import importlib
import os
from types import ModuleType

import pytest

EXTRAS: dict[str, tuple[str, ...]] = {
    "marl": ("supersuit", "stable_baselines3", "torchrl", "tensordict"),
    "ray": ("ray",),
}
"""Each optional extra of pyproject.toml and the modules the tests import from it."""
REQUIRE_ENV = "INTERSECTION_REQUIRE_EXTRAS"
"""Set to 1 to turn a missing extra into a failure (CI)."""


def missing_reason(extra: str) -> str:
    """The skip reason for a missing ``extra``."""
    return f'needs the {extra} extra: pip install -e ".[{extra}]"'


def require(extra: str, *modules: str) -> ModuleType:
    """Import ``modules`` (default: every module of ``extra``) and return the first; skip the calling test (or
    module) naming ``extra`` when one is missing, or fail under ``INTERSECTION_REQUIRE_EXTRAS=1``."""
    __tracebackhide__ = True  # pytest reports the skip at the test's line, not here
    if extra not in EXTRAS:
        raise ValueError(f"unknown extra {extra!r}; known: {', '.join(EXTRAS)}")
    names = modules or EXTRAS[extra]
    loaded = []
    for name in names:
        try:
            loaded.append(importlib.import_module(name))
        except ImportError as err:
            reason = f"{missing_reason(extra)} ({err})"
            if os.environ.get(REQUIRE_ENV) == "1":
                pytest.fail(f"{REQUIRE_ENV}=1 but {reason}", pytrace=False)
            pytest.skip(reason, allow_module_level=True)
    return loaded[0]
