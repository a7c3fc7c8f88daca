"""Fixtures shared by the trainer tests."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def ray_instance():
    """A Ray instance of this machine only (2 CPUs, no dashboard, 127.0.0.1), shut down after the module."""
    ray = pytest.importorskip("ray", reason="the Ray backend needs the distributed extra")
    ray.init(num_cpus=2, include_dashboard=False, address="local", _node_ip_address="127.0.0.1", log_to_driver=False)
    yield ray
    ray.shutdown()
