"""Shared pytest fixtures for every evspec package (see evspec_driver/testing.py).

- every test process keeps DDS on loopback (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST);
- ``ros_domain_id``: a ROS_DOMAIN_ID of the test's own;
- ``ros``: a private rclpy context + executor on that domain, closed after the test;
- ``ros_env``: an environment dict for child processes on the same private domain.
"""

import itertools
import os

import pytest

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
# The project's Fast DDS profile (big shared-memory segments, UDP on loopback only), as
# env.sh sets it, so tests run the transport configuration users run.
os.environ.setdefault('FASTRTPS_DEFAULT_PROFILES_FILE', os.path.join(
    os.path.dirname(os.path.abspath(__file__)), 'evspec_driver', 'config', 'fastdds_evspec.xml'))

# Domains 100..199, offset by process id so concurrent test runs rarely meet; 0..99 are
# left to people's interactive shells (env.sh defaults to 42).
_DOMAIN_BASE = 100
_domain_counter = itertools.count(os.getpid() % 100)


@pytest.fixture
def ros_domain_id():
    """A ROS_DOMAIN_ID for this test alone (100..199)."""
    return _DOMAIN_BASE + next(_domain_counter) % 100


@pytest.fixture
def ros(ros_domain_id):
    """A private rclpy context with an executor and a bounded spin-until helper."""
    from evspec_driver.testing import RosTestContext
    test_context = RosTestContext(ros_domain_id)
    yield test_context
    test_context.close()


@pytest.fixture
def ros_env(ros_domain_id):
    """Environment for child processes: loopback-only DDS on the test's private domain."""
    env = dict(os.environ)
    env.update(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_DOMAIN_ID=str(ros_domain_id))
    return env
