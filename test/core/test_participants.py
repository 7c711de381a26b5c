"""Each node process gets a Fast DDS profile with a participant id of its own."""
import socket
import xml.etree.ElementTree as ET

import pytest

from overlay_nodes.errors import ConfigError
from overlay_nodes.launcher.participants import (FIRST_ID, MAX_ID, NS, ParticipantIds, data_port,
                                        discovery_port)
from overlay_nodes.resources import config_dir


def _id_of(path):
    root = ET.parse(path).getroot()
    assert root.tag == f'{{{NS}}}profiles'           # the default namespace, no prefixes
    assert 'ns0:' not in path.read_text()
    participant = next(p for p in root.iter(f'{{{NS}}}participant')
                       if p.get('is_default_profile') == 'true')
    return int(participant.find(f'{{{NS}}}rtps/{{{NS}}}participantID').text)


def test_fresh_ids_from_the_graph_profile(tmp_path):
    ids = ParticipantIds(config_dir() / 'fastdds.xml', tmp_path, domain=57, shm_dir=tmp_path)
    first, second, again = (ids.profile_for(n) for n in ('tracker', 'compositor', 'tracker'))
    assert [_id_of(p) for p in (first, second, again)] == [FIRST_ID, FIRST_ID + 1,
                                                           FIRST_ID + 2]
    assert again.name == f'tracker-{FIRST_ID + 2}.xml' and first.exists()
    # Everything else of the graph's profile is kept: the shared-memory transport too.
    assert '<segment_size>67108864</segment_size>' in again.read_text()


def test_skips_an_id_whose_discovery_port_is_taken(tmp_path):
    domain = 58
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(('127.0.0.1', discovery_port(domain, FIRST_ID)))
        ids = ParticipantIds(config_dir() / 'fastdds.xml', tmp_path, domain=domain,
                             shm_dir=tmp_path)
        assert _id_of(ids.profile_for('ingest')) == FIRST_ID + 1


def test_skips_an_id_whose_shared_memory_port_a_killed_process_left(tmp_path):
    """Fast DDS removes /dev/shm/fastrtps_port<port> on a clean exit; a kill leaves it
    (seen: fastrtps_port30411 after a kill of participant 0 in domain 92)."""
    assert data_port(92, 0) == 30411
    domain = 59
    (tmp_path / f'fastrtps_port{data_port(domain, FIRST_ID)}').write_bytes(b'')
    (tmp_path / f'fastrtps_port{data_port(domain, FIRST_ID + 1)}_el').write_bytes(b'')
    ids = ParticipantIds(config_dir() / 'fastdds.xml', tmp_path / 'out', domain=domain,
                         shm_dir=tmp_path)
    assert _id_of(ids.profile_for('tracker')) == FIRST_ID + 1
    # With every other id taken, the left-behind port is still better than none.
    for i in range(FIRST_ID + 2, MAX_ID + 1):
        (tmp_path / f'fastrtps_port{data_port(domain, i)}').write_bytes(b'')
    assert _id_of(ids.profile_for('compositor')) == FIRST_ID


def test_a_profile_without_a_default_participant_is_refused(tmp_path):
    profile = tmp_path / 'p.xml'
    profile.write_text(f'<profiles xmlns="{NS}"><participant profile_name="a">'
                       '<rtps/></participant></profiles>')
    with pytest.raises(ConfigError, match='no default participant profile'):
        ParticipantIds(profile, tmp_path / 'out', domain=1)
    profile.write_text('<profiles')
    with pytest.raises(ConfigError, match='cannot be read'):
        ParticipantIds(profile, tmp_path / 'out', domain=1)
