"""A DDS participant id of its own for every node process of a run.

Fast DDS gives a new participant the lowest free participant id, and with it that id's
shared-memory ports. A node restarted after a crash therefore takes the killed process's
id and ports, and a port whose reader was killed keeps the new reader waiting for its
first sample for seconds after a ``SIGKILL`` (not after a clean exit, nor with a fresh
id; Fast DDS issues #2057 and #5053 describe the same). So the launcher starts each
process with a profile derived from the graph's, with ``<participantID>`` set to an id
not used before in the run whose discovery port is free and whose shared-memory port no
killed process left behind (a clean exit removes ``/dev/shm/fastrtps_port<port>``, a kill
leaves it: checked here), so that a run started after a crash does not meet the same
wait.
"""
from __future__ import annotations

import socket
import xml.etree.ElementTree as ET
from pathlib import Path

from ..errors import ConfigError

__all__ = ['ParticipantIds', 'discovery_port', 'data_port']

NS = 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'
# Ids below this stay for the processes that pick their own (the launcher, probes, tools).
FIRST_ID = 10
MAX_ID = 119       # the RTPS port formula leaves 120 ids per domain


def discovery_port(domain: int, participant_id: int) -> int:
    """The RTPS metatraffic unicast port (PB 7400, DG 250, PG 2, d1 10)."""
    return 7400 + 250 * domain + 10 + 2 * participant_id


def data_port(domain: int, participant_id: int) -> int:
    """The RTPS user-traffic unicast port (d3 11), which names the shared-memory port."""
    return 7400 + 250 * domain + 11 + 2 * participant_id


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(('127.0.0.1', port))
        except OSError:
            return False
    return True


class ParticipantIds:
    """Writes one profile per node process into ``out_dir``, each with a fresh id.

    ``profile`` is the graph's Fast DDS profile file; its default participant profile
    (``is_default_profile="true"``) gets the id.
    """

    def __init__(self, profile: str | Path, out_dir: Path, domain: int, *,
                 shm_dir: str | Path = '/dev/shm'):
        self.out_dir, self.domain, self.shm_dir = Path(out_dir), int(domain), Path(shm_dir)
        self.used: set[int] = set()
        try:
            self.tree = ET.parse(profile)
        except (OSError, ET.ParseError) as exc:
            raise ConfigError(f'the Fast DDS profile {profile} cannot be read: {exc}') from None
        self.participant = next(
            (p for p in self.tree.iter(f'{{{NS}}}participant')
             if p.get('is_default_profile') == 'true'), None)
        if self.participant is None:
            raise ConfigError(f'the Fast DDS profile {profile} has no default participant '
                              'profile (is_default_profile="true")')

    def _next_id(self) -> int:
        """The lowest id not used in this run whose discovery port is free, preferring one
        whose shared-memory port no killed process left (those pile up in /dev/shm until
        cleaned; with all taken, Fast DDS's own recovery of such a port is the fallback)."""
        fallback = None
        for i in range(FIRST_ID, MAX_ID + 1):
            if i in self.used or not _port_free(discovery_port(self.domain, i)):
                continue
            if not (self.shm_dir / f'fastrtps_port{data_port(self.domain, i)}').exists():
                return i
            fallback = i if fallback is None else fallback
        if fallback is None:
            raise ConfigError(f'no free DDS participant id left in domain {self.domain}')
        return fallback

    def profile_for(self, name: str) -> Path:
        """A profile for a new process of node ``name``: the graph's, with a fresh id."""
        pid = self._next_id()
        self.used.add(pid)
        rtps = self.participant.find(f'{{{NS}}}rtps')
        if rtps is None:
            rtps = ET.SubElement(self.participant, f'{{{NS}}}rtps')
        element = rtps.find(f'{{{NS}}}participantID')
        if element is None:
            element = ET.Element(f'{{{NS}}}participantID')
            rtps.insert(0, element)
        element.text = str(pid)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        path = self.out_dir / f'{name}-{pid}.xml'
        ET.register_namespace('', NS)
        self.tree.write(path, encoding='UTF-8', xml_declaration=True)
        return path
