"""Shared pytest configuration (generic).

ROS isolation: every test run (each pytest process, and each pytest-xdist worker) uses its
own ROS_DOMAIN_ID, set before any test creates a ROS context: from the process id, or under
pytest-xdist from the run's id plus the worker's number (`make test` runs two workers);
processes the tests start inherit it. Set CASE_TEST_ROS_DOMAIN_ID to choose it (worker n
of pytest-xdist then uses that id + n).
"""

from __future__ import annotations

import os
import signal

import pytest

# Fast DDS accepts domain ids 0..232 (port numbers); 0 is the default of everyone else.
_DOMAIN_LO, _DOMAIN_N = 1, 200


def _domain_id() -> int:
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")  # gw0, gw1, ...
    n = int(worker[2:]) if worker[2:].isdigit() else 0
    if os.environ.get("CASE_TEST_ROS_DOMAIN_ID"):
        return int(os.environ["CASE_TEST_ROS_DOMAIN_ID"]) + n  # a worker's own, from there
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID", "")  # one hex id shared by the workers
    if worker and run:
        # consecutive ids from one base per run: the workers of a run never share a domain
        return _DOMAIN_LO + (int(run, 16) + n) % _DOMAIN_N
    return _DOMAIN_LO + os.getpid() % _DOMAIN_N


def pytest_configure(config: pytest.Config) -> None:
    os.environ["ROS_DOMAIN_ID"] = str(_domain_id())


@pytest.fixture(scope="session")
def ros_domain_id() -> int:
    """The ROS_DOMAIN_ID of this test run."""
    return int(os.environ["ROS_DOMAIN_ID"])


@pytest.fixture(scope="module")
def one_thread():
    """Torch on one thread for a test module: small convolutions on busy cores are much
    faster (and reproducible) on one thread, and the policy node uses one too."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(autouse=True)
def stop_signals_restored():
    """SIGINT and SIGTERM as they were before each test: code under test may ignore them
    on purpose (spin.let_the_stop_finish, train.py after a stop), and a disposition left
    behind would reach later tests and the processes they start (SIG_IGN is inherited)."""
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for signum, handler in before.items():
        signal.signal(signum, handler)
