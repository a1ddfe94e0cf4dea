"""Fixtures of the tuning tests (see tuning_setup.py for the shared settings)."""

from __future__ import annotations

import pytest
from tuning_setup import two_scenarios


@pytest.fixture(scope="session")
def scenarios():
    return two_scenarios()
