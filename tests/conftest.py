"""Shared pytest configuration: the `e2e` marker and the SITL process-stack fixture."""

from __future__ import annotations

from sitl_helpers import sitl_stack, warm_jit_cache  # noqa: F401  (fixtures for every module)


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        "e2e: end-to-end SITL tests with real processes, UDP sockets and Zenoh sessions",
    )
