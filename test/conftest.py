"""Shared test fixtures: isolated ROS 2 domains and the project's environment."""
from __future__ import annotations

import itertools
import os
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# Never let DDS discovery leave this machine, whatever the caller's environment says.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('HOME', str(ROOT))
os.environ.setdefault('ROS_LOG_DIR', str(ROOT / 'log' / 'ros'))
os.environ.setdefault('MPLBACKEND', 'Agg')

# Each test graph gets its own domain. pytest-xdist workers take disjoint residues of 1..100
# (worker k of W: the domains d with (d - 1) % W == k), so two graphs running at once never share
# a domain; a worker's start within its share is pid-based, so repeated runs do not reuse the
# domain a leftover process of the last run might still be in.
_WORKER = int(os.environ.get('PYTEST_XDIST_WORKER', 'gw0').lstrip('gw') or 0)
_WORKERS = max(1, int(os.environ.get('PYTEST_XDIST_WORKER_COUNT', '1')))
_SHARE = 100 // _WORKERS
_DOMAINS = itertools.count((os.getpid() * 7) % _SHARE)


def fresh_domain() -> int:
    """A ROS_DOMAIN_ID (1..100) no other graph of this test run has used (also for module fixtures)."""
    return 1 + _WORKER + _WORKERS * (next(_DOMAINS) % _SHARE)


def installed_executable(name: str) -> str:
    """Path of an executable that colcon installed (what `ros2 run improper_mixer X` runs)."""
    path = ROOT / 'install' / 'improper_mixer' / 'lib' / 'improper_mixer' / name
    if not path.exists():
        pytest.fail(f'{path} is missing: run scripts/setup.sh (colcon build) first')
    return str(path)


@pytest.fixture
def ros_domain(monkeypatch):
    """A fresh ROS_DOMAIN_ID for this test, exported to child processes."""
    domain = fresh_domain()
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    return domain


@pytest.fixture
def install_exe():
    """:func:`installed_executable` as a fixture."""
    return installed_executable
