"""Shared fixtures of the test suite."""

from __future__ import annotations

import pytest

from hrc_torchrl.assembly import Assembly, load_assembly


@pytest.fixture(scope="session")
def folder_assembly() -> Assembly:
    """The default folder (``conf/assembly/folder.yaml``, SPEC §1)."""
    return load_assembly("folder")
