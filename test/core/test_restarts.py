"""The launcher's restart policy."""
import pytest

from overlay_nodes.errors import ConfigError
from overlay_nodes.launcher.restarts import RestartPolicy


def test_crashes_are_restarted_up_to_the_limit():
    policy = RestartPolicy('on-failure', 2)
    assert policy.decide('tracker', -9) is None
    assert policy.decide('tracker', 1) is None
    assert 'after 2 restarts' in policy.decide('tracker', -9)
    assert policy.decide('compositor', -11) is None          # counted per node


def test_what_is_not_restarted():
    policy = RestartPolicy('on-failure', 3)
    assert 'refused its configuration' in policy.decide('registration', 2)
    assert 'not restarted' in policy.decide('console', -9)      # not a node of the graph
    assert policy.decide('recorder', -9) is None        # it writes the bag's next segment
    assert 'during the replay' in policy.decide('tracker', 0)
    assert 'killed by SIGKILL' in RestartPolicy('never').decide('ingest', -9)


def test_bad_policy_is_refused():
    with pytest.raises(ConfigError, match='on-failure'):
        RestartPolicy('always')
    with pytest.raises(ConfigError, match='max_restarts'):
        RestartPolicy('on-failure', -1)
