"""Shared pytest configuration: the slow marker switch and the real-data location."""

from __future__ import annotations

import pytest

from hapticpose.data import DEFAULT_DATA_DIR


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--runslow", action="store_true", default=False,
                     help="also run tests marked slow (long real-data and closed-loop suites)")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--runslow") or "slow" in (config.getoption("-m") or ""):
        return
    skip_slow = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip_slow)


@pytest.fixture(scope="session")
def real_data_dir():
    """The published dataset, or skip when it is not beside the project."""
    if not DEFAULT_DATA_DIR.exists():
        pytest.skip(f"published dataset not found at {DEFAULT_DATA_DIR}")
    return DEFAULT_DATA_DIR
