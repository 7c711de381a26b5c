"""Case files: validation, units, and the cue's 3D key points by ray casting."""
import numpy as np
import pytest
import trimesh
import yaml

from overlay_nodes.case import Cue, cast_cue_points, load_case, write_case
from overlay_nodes.errors import CaseError
from overlay_nodes.geometry import CameraModel, make_pose, project_points

CAM = CameraModel(np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]]), np.zeros(5),
                  640, 480)
T_KEY = make_pose(np.eye(3), [0.002, -0.001, 0.1])


def _write(tmp_path, points, *, radius=0.02, T=T_KEY, units='m'):
    trimesh.creation.icosphere(subdivisions=4, radius=radius).export(tmp_path / 'organ.ply')
    write_case(tmp_path / 'case.yaml',
               structures=[{'name': 'prostate', 'mesh': 'organ.ply', 'color': [1, 0.5, 0.2],
                            'registration_target': True}],
               keyframe_index=0, T_cam_model=T, cues=[Cue('c', np.asarray(points, float))])
    if units == 'mm':
        doc = yaml.safe_load((tmp_path / 'case.yaml').read_text())
        doc['units'] = 'mm'
        (tmp_path / 'case.yaml').write_text(yaml.safe_dump(doc))
    return tmp_path / 'case.yaml'


def test_cue_points_lie_on_the_model_and_reproject(tmp_path):
    pts = [[300, 220], [340, 230], [330, 260], [310, 250]]
    case = load_case(_write(tmp_path, pts))
    (p3,) = cast_cue_points(case, CAM)
    # On the sphere's surface, on the near side (facing the camera).
    assert np.allclose(np.linalg.norm(p3, axis=1), 0.02, atol=2e-4)
    assert np.all(p3[:, 2] < 0)
    uv, _ = project_points(CAM, T_KEY, p3)
    assert np.allclose(uv, pts, atol=1e-6)


def test_ray_that_misses_names_the_point(tmp_path):
    case = load_case(_write(tmp_path, [[320, 240], [630, 10]]))
    with pytest.raises(CaseError, match=r'point 1 at \(630.0, 10.0\)'):
        cast_cue_points(case, CAM)


def test_units_mm_scale_meshes_and_translation(tmp_path):
    T = make_pose(np.eye(3), [2.0, -1.0, 100.0])
    case = load_case(_write(tmp_path, [[320, 240]], radius=20.0, T=T, units='mm'))
    assert np.allclose(case.keyframe_T_cam_model[:3, 3], [0.002, -0.001, 0.1])
    assert np.isclose(case.structures[0].mesh.bounding_sphere.primitive.radius, 0.02, rtol=0.01)


def test_bad_case_files(tmp_path):
    path = _write(tmp_path, [[320, 240]])
    doc = yaml.safe_load(path.read_text())
    bad = dict(doc, keyframe={'index': 0, 'T_cam_model': (2 * np.eye(4)).tolist()})
    path.write_text(yaml.safe_dump(bad))
    with pytest.raises(CaseError, match='not a rigid'):
        load_case(path)
    path.write_text(yaml.safe_dump(dict(doc, model=[dict(doc['model'][0], mesh='gone.ply')])))
    with pytest.raises(CaseError, match='does not exist'):
        load_case(path)
    path.write_text(yaml.safe_dump(dict(doc, cues=[{'points_px': [[1, float('nan')]]}])))
    with pytest.raises(CaseError, match='NaN'):
        load_case(path)
    path.write_text('case_format: 1\nmodel: [')
    with pytest.raises(CaseError, match='not valid YAML'):
        load_case(path)


@pytest.mark.parametrize('change, message', [
    (lambda d: d.update(units=['m']), 'units must be'),
    (lambda d: d['model'][0].update(color='red'), 'color must be three numbers'),
    (lambda d: d['model'][0].update(color=0.5), 'color must be three numbers'),
    (lambda d: d['model'][0].update(registration_target='false'),
     'registration_target must be true or false'),
    (lambda d: d['cues'][0].update(closed='no'), 'closed must be true or false'),
    (lambda d: d['cues'][0].update(width_px='wide'), 'width_px must be a positive number'),
    (lambda d: d.update(case_format=True), 'case_format must be 1'),
    (lambda d: d['keyframe'].update(index=True), 'keyframe.index must be'),
    (lambda d: d['model'][0].update(name=None), r'model\[0\]\.name must be a non-empty'),
    (lambda d: d['model'][0].update(name=' '), r'model\[0\]\.name must be a non-empty'),
    (lambda d: d['model'].append(dict(d['model'][0], registration_target=False)),
     r"model\[1\]\.name 'prostate' is given twice"),
    (lambda d: d['cues'].append(dict(d['cues'][0])), r"cues\[1\]\.name 'c' is given twice"),
    (lambda d: d['model'].append('organ.ply'), r'model\[1\] must be a mapping'),
])
def test_a_value_of_the_wrong_type_is_named_not_taken(tmp_path, change, message):
    """A value of the wrong type is one clear error, never a traceback nor a silent
    reading (a quoted "false" is a string, which Python would take for true)."""
    path = _write(tmp_path, [[320, 240]])
    doc = yaml.safe_load(path.read_text())
    change(doc)
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(CaseError, match=message):
        load_case(path)


def test_a_nul_in_a_path_and_a_deep_nesting_are_named(tmp_path):
    path = _write(tmp_path, [[320, 240]])
    doc = yaml.safe_load(path.read_text())
    doc['model'][0]['mesh'] = 'organ\0.ply'
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(CaseError, match='not a file name'):
        load_case(path)
    path.write_text('case_format: 1\nmodel: ' + '[' * 5000 + ']' * 5000 + '\n')
    with pytest.raises(CaseError, match='nests too deeply|not valid YAML'):
        load_case(path)


def test_empty_non_manifold_and_oversized_inputs_are_named(tmp_path):
    import trimesh
    path = _write(tmp_path, [[320, 240]])
    doc = yaml.safe_load(path.read_text())
    mesh_path = path.parent / doc['model'][0]['mesh']
    good = trimesh.load_mesh(mesh_path)
    # Three triangles on one edge: not manifold.
    fin = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]],
                          [[0, 1, 2], [0, 1, 3], [0, 1, 4]], process=False)
    trimesh.util.concatenate([good, fin]).export(mesh_path)
    with pytest.raises(CaseError, match='not manifold'):
        load_case(path)
    vertices = good.vertices.copy()
    vertices[0] = np.nan            # processing would drop its faces and say nothing
    trimesh.Trimesh(vertices, good.faces, process=False).export(mesh_path)
    with pytest.raises(CaseError, match='non-finite vertices'):
        load_case(path)
    mesh_path.write_text('ply\nformat ascii 1.0\nelement vertex 0\nelement face 0\n'
                         'property list uchar int vertex_indices\nend_header\n')
    with pytest.raises(CaseError, match='no triangles|cannot be read'):
        load_case(path)
    path.write_text('#' * (2 << 20))
    with pytest.raises(CaseError, match='larger than'):
        load_case(path)


def test_mesh_paths_stay_inside_the_case_folder(tmp_path):
    path = _write(tmp_path, [[320, 240]])
    doc = yaml.safe_load(path.read_text())
    outside = tmp_path.parent / f'{tmp_path.name}_outside.ply'
    (path.parent / doc['model'][0]['mesh']).rename(outside)
    path.write_text(yaml.safe_dump(dict(doc, model=[dict(doc['model'][0],
                                                         mesh=f'../{outside.name}')])))
    with pytest.raises(CaseError, match='outside the case folder'):
        load_case(path)
    assert load_case(path, allow_outside=True).structures[0].name == doc['model'][0]['name']
