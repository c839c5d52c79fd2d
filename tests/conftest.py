"""Shared pytest configuration: the SITL process-stack fixtures (the `e2e` marker is
declared in pyproject.toml, and pytest runs with --strict-markers)."""

from __future__ import annotations

import os

# pymavlink picks MAVLink 2 or 1 for mavutil when mavutil is first imported: set it before
# any test module imports it, whatever the order in which pytest collects them
os.environ.setdefault("MAVLINK20", "1")

from sitl_helpers import sitl_stack, warm_jit_cache  # noqa: F401  (fixtures for every module)
