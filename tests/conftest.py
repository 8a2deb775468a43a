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


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Run the modules marked ``slow`` (``pytestmark = pytest.mark.slow``: the long end-to-end
    ones) first, each module's tests in their own order. With ``.ci/run``'s ``-n 2 --dist
    loadfile`` each module runs whole on one worker, in this order as workers free up, so the
    long modules no longer come last, by name, with the other worker idle."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)  # stable
