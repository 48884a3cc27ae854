"""Fixtures of the multi-host tests: the lab cell on three network namespaces (tests/multihost/netns.py)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from tests.multihost.netns import NetnsCell, netns_cell_up


@pytest.fixture(scope="module")
def netns_cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[NetnsCell]:
    """The lab cell over plain tcp/ on three namespaces, ready (the scheduler and every service answer)."""
    with netns_cell_up(tmp_path_factory.mktemp("netns")) as cell:
        cell.ready_s = cell.wait_ready()
        yield cell


@pytest.fixture(scope="module")
def netns_cell_tls(tmp_path_factory: pytest.TempPathFactory) -> Iterator[NetnsCell]:
    """The same cell over mutual TLS with access control (PKI from `flexcell pki init`)."""
    with netns_cell_up(tmp_path_factory.mktemp("netns-tls"), secure=True) as cell:
        cell.ready_s = cell.wait_ready()
        yield cell
