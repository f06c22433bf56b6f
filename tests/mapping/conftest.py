"""The shipped Ward table, loaded once per module."""
from __future__ import annotations

import pytest

from roughtorch import mapping as M


@pytest.fixture(scope="module")
def ward_table():
    return M.get_table("ward")
