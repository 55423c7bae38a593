"""tests/conftest.py's ROS domains: the workers of one pytest-xdist run never share one."""

from __future__ import annotations

import uuid

import pytest
from conftest import _domain_id

WORKER_VARS = ("PYTEST_XDIST_WORKER", "PYTEST_XDIST_TESTRUNUID", "CASE_TEST_ROS_DOMAIN_ID")


@pytest.fixture
def env(monkeypatch):
    for name in WORKER_VARS:
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


def test_two_workers_of_a_run_get_two_valid_domains(env) -> None:
    for i in range(300):
        env.setenv("PYTEST_XDIST_TESTRUNUID", uuid.UUID(int=i * 7919 + 5).hex)
        ids = []
        for worker in ("gw0", "gw1"):
            env.setenv("PYTEST_XDIST_WORKER", worker)
            ids.append(_domain_id())
        assert ids[0] != ids[1] and all(1 <= d <= 200 for d in ids), ids


def test_a_chosen_domain_is_the_first_workers_and_the_next_is_the_seconds(env) -> None:
    env.setenv("CASE_TEST_ROS_DOMAIN_ID", "7")
    assert _domain_id() == 7  # one process
    env.setenv("PYTEST_XDIST_TESTRUNUID", uuid.uuid4().hex)
    env.setenv("PYTEST_XDIST_WORKER", "gw0")
    assert _domain_id() == 7
    env.setenv("PYTEST_XDIST_WORKER", "gw1")
    assert _domain_id() == 8

