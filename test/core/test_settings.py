"""Parameters: one declaration per node, the YAML holds only overrides, typos are refused."""
import dataclasses

import pytest
import yaml

from overlay_nodes import graph
from overlay_nodes.errors import ConfigError
from overlay_nodes.launcher.plan import node_values, plan_graph
from overlay_nodes.resources import config_dir
from overlay_nodes.settings import (NODE_PARAMETERS, LauncherSettings, build,
                                    check_parameter_file, parameter_names)


def _write(tmp_path, doc) -> str:
    path = tmp_path / 'params.yaml'
    path.write_text(yaml.safe_dump(doc))
    return str(path)


def test_the_shipped_graph_yaml_declares_only_known_keys():
    check_parameter_file(config_dir() / 'graph.yaml')


def test_every_node_of_the_graph_has_its_parameters():
    assert set(graph.NODES) | {graph.SECOND_EYE, 'overlay_launch'} == set(NODE_PARAMETERS)
    names = parameter_names('registration')
    assert 'pnp.ransac_threshold_px' in names and 'silhouette.grid_px' in names
    assert len(names) == len(set(names))      # no two groups declare the same name


@pytest.mark.parametrize('doc, expected', [
    ({'tracker': {'ros__parameters': {'fb_treshold_px': 1.0}}}, "no parameter 'fb_treshold_px'"),
    ({'registration': {'ros__parameters': {'pnp': {'ransac_treshold_px': 2}}}},
     "'pnp.ransac_treshold_px'"),
    ({'trackr': {'ros__parameters': {'win_size': 21}}}, "section 'trackr' names no node"),
    ({'tracker': {'win_size': 21}}, 'needs a "ros__parameters" mapping'),
    ({'/**': {'ros__parameters': {'no_such_key': 1}}}, "no parameter 'no_such_key'"),
])
def test_a_key_no_node_declares_is_refused(tmp_path, doc, expected):
    with pytest.raises(ConfigError, match=expected.replace('(', r'\(').replace(')', r'\)')):
        check_parameter_file(_write(tmp_path, doc))


def test_ros_own_parameters_and_shared_keys_are_accepted(tmp_path):
    check_parameter_file(_write(tmp_path, {
        '/**': {'ros__parameters': {'use_sim_time': True, 'frame_id': 'left_optical'}},
        '/tracker': {'ros__parameters': {
            'qos_overrides': {graph.IMAGE.path: {'subscription': {'depth': 1}}}}}}))


def test_values_are_typed_and_validated(tmp_path):
    assert build(LauncherSettings, {'max_restarts': 5}).max_restarts == 5
    with pytest.raises(ConfigError, match='max_restarts must be int'):
        build(LauncherSettings, {'max_restarts': 'five'})
    with pytest.raises(ConfigError, match='prefork must be bool'):
        build(LauncherSettings, {'prefork': 'yes'})


def test_every_default_is_valid_once_the_run_values_are_given(small_surgery, tmp_path):
    bag, case, _ = small_surgery
    plan = plan_graph(bag, case, record=tmp_path / 'rec')
    for name in graph.NODES:
        for cls, prefix in NODE_PARAMETERS[name]:
            built = build(cls, node_values(plan, name), prefix)
            assert dataclasses.is_dataclass(built)


def test_the_launcher_refuses_a_mistyped_or_out_of_range_file(small_surgery, tmp_path):
    bag, case, _ = small_surgery
    typo = _write(tmp_path, {'compositor': {'ros__parameters': {'jpeg_qualty': 90}}})
    with pytest.raises(ConfigError, match="no parameter 'jpeg_qualty'"):
        plan_graph(bag, case, record=tmp_path / 'rec', params=typo)
    out_of_range = _write(tmp_path, {'compositor': {'ros__parameters': {'jpeg_quality': 0}}})
    with pytest.raises(ConfigError, match='jpeg_quality must be in 1..100'):
        plan_graph(bag, case, record=tmp_path / 'rec', params=out_of_range)
    core_range = _write(tmp_path, {'tracker': {'ros__parameters': {'win_size': 4}}})
    with pytest.raises(ConfigError, match='tracker: win_size must be odd'):
        plan_graph(bag, case, record=tmp_path / 'rec', params=core_range)
    wrong_type = _write(tmp_path, {'tracker': {'ros__parameters': {'win_size': 'big'}}})
    with pytest.raises(ConfigError, match='win_size must be int'):
        plan_graph(bag, case, record=tmp_path / 'rec', params=wrong_type)


@pytest.mark.parametrize('rate', [0.0, -1.0, 1e-300, 100.5, float('nan'), float('inf')])
def test_a_replay_rate_that_would_never_end_or_means_nothing_is_refused(small_surgery,
                                                                       tmp_path, rate):
    """A rate far below a thousandth (1e-300 took the replay forever), or outside what
    ingest replays, is refused before any node starts; the ingest's own setting too."""
    from overlay_nodes.io.replay import ReplaySettings
    bag, case, _ = small_surgery
    with pytest.raises(ConfigError, match=r'--rate must be in \[0.001, 100\]'):
        plan_graph(bag, case, record=tmp_path / 'rec', rate=rate)
    with pytest.raises(ConfigError, match=r'rate must be in \[0.001, 100\]'):
        ReplaySettings(rate=rate)
    assert plan_graph(bag, case, record=tmp_path / 'rec', rate=1e-3).rate == 1e-3
