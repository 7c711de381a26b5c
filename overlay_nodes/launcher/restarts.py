"""The launcher's restart policy: which node exits are restarted, and how often.

Pure logic, no ROS: the launcher asks :meth:`RestartPolicy.decide` about every node that
exited during a run and carries out the answer.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from ..errors import ConfigError

__all__ = ['RestartPolicy', 'RESTARTABLE', 'CONFIG_EXIT_CODE', 'INCOMPLETE_EXIT_CODE',
           'describe_exit']

# Every node; a restarted recorder writes a new segment of the bag (bag_segments).
RESTARTABLE = ('ingest', 'tracker', 'registration', 'compositor', 'recorder')
# A node that exits with this code refused its configuration: a restart would only refuse
# it again (see nodes.common.spin_node).
CONFIG_EXIT_CODE = 2
# The recorder ends the run with 0 (the last frame was recorded) or with this code (the
# replay ended but the last frame never came): neither is a failure to restart.
INCOMPLETE_EXIT_CODE = 3


def describe_exit(code: int) -> str:
    if code < 0:
        import signal
        try:
            return f'killed by {signal.Signals(-code).name}'
        except ValueError:
            return f'killed by signal {-code}'
    return f'exited with code {code}'


@dataclass
class RestartPolicy:
    """``on-failure``: restart a crashed or killed node, at most ``max_restarts`` times per
    node and run; ``never``: any node that dies ends the run."""

    mode: str = 'on-failure'
    max_restarts: int = 3
    counts: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.mode not in ('on-failure', 'never'):
            raise ConfigError(f'restart must be "on-failure" or "never", got {self.mode!r}')
        if not isinstance(self.max_restarts, int) or self.max_restarts < 0:
            raise ConfigError(f'max_restarts must be an integer >= 0, got {self.max_restarts!r}')

    def decide(self, node: str, code: int) -> str | None:
        """None to restart ``node`` now (counted), else why the run must end."""
        why = f'node {node} {describe_exit(code)}'
        if code == 0:
            return f'{why} during the replay'
        if self.mode == 'never':
            return f'{why} (restart policy: never)'
        if node not in RESTARTABLE:
            return f'{why}; it is not restarted'
        if code == CONFIG_EXIT_CODE:
            return f'{why}: it refused its configuration'
        if self.counts.get(node, 0) >= self.max_restarts:
            return f'{why} after {self.max_restarts} restarts'
        self.counts[node] = self.counts.get(node, 0) + 1
        return None
