"""Shared pytest configuration: the SITL process-stack fixtures (the `e2e` marker is
declared in pyproject.toml, and pytest runs with --strict-markers)."""

from __future__ import annotations

from sitl_helpers import sitl_stack, warm_jit_cache  # noqa: F401  (fixtures for every module)
