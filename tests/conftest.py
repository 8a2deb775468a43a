"""Shared fixtures of the test suite."""

from __future__ import annotations

import pytest
import torch

from hrc_torchrl.problem.assembly import Assembly, load_assembly


@pytest.fixture(scope="session")
def folder_assembly() -> Assembly:
    """The default folder (``conf/assemblies/folder.yaml``, docs/model.md §1)."""
    return load_assembly("folder")


@pytest.fixture(autouse=True, scope="session")
def _single_thread():
    """The batched env and the tiny networks step small tensors: extra intra-op threads only
    contend (several times slower on a busy 2-core machine). Training sets its own count."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
