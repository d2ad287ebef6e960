"""Every validation rule of the .frep format, of a patch object's perturbations and of a scene has its own
hostile case: a valid document with exactly that one rule broken, refused with that rule's
sentence (the corpus of tests/data/hostile/ covers whole files; this covers each branch). The
valid control loads with exactly the values it holds."""

import json
import math

import numpy as np
import pytest
from conftest import DATA

from frepd.errors import FrepdInputError
from frepd.io.frep_format import load_frep
from frepd.scene import load_scene

SQUARE = {"vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], "triangles": [[0, 1, 2], [1, 3, 2]]}
PERTURBATION = {"patch": [0], "barycentric": [[0.34, 0.33, 0.33]], "height": [0.02], "radii": [[0.05, 0.04, 0.03]],
                "angle": [0.25], "amplitude": [0.01]}


def document(**changes) -> dict:
    doc = {"format": "frep", "version": 1, "kind": "shell", "base_mesh": json.loads(json.dumps(SQUARE)),
           "perturbations": json.loads(json.dumps(PERTURBATION))}
    for key, value in changes.items():
        section, _, field = key.partition("__")
        if field:
            doc[section][field] = value
        else:
            doc[section] = value
    return doc


def load(tmp_path, doc):
    path = tmp_path / "case.frep"
    path.write_text(json.dumps(doc))
    return load_frep(path)


def test_valid_control_loads_with_its_values(tmp_path):
    obj, material, spec = load(tmp_path, document())
    assert obj.kind == "shell" and material is None and spec.version == 1
    np.testing.assert_array_equal(obj.vertices, np.asarray(SQUARE["vertices"], dtype=float))
    np.testing.assert_array_equal(obj.triangles, SQUARE["triangles"])
    pert = obj.perturbations
    assert pert["patch"].tolist() == [0]
    assert pert["barycentric"].tolist() == [[0.34, 0.33, 0.33]]
    assert pert["height"].tolist() == [0.02] and pert["angle"].tolist() == [0.25]
    assert pert["radii"].tolist() == [[0.05, 0.04, 0.03]] and pert["amplitude"].tolist() == [0.01]
    # the bump sits where the format says: centre Σ b_k X_k + height·n, n = +z (counter-clockwise in xy)
    centres, axes, radii = obj.world_perturbations()
    np.testing.assert_allclose(centres[0], [0.33, 0.33, 0.02], rtol=0, atol=1e-15)
    np.testing.assert_allclose(axes[0][:, 0], [math.cos(0.25), math.sin(0.25), 0.0], rtol=0, atol=1e-15)


def test_good_shell_of_the_corpus_loads_with_its_values():
    obj, _, _ = load_frep(DATA / "hostile" / "good_shell.frep")
    assert obj.kind == "shell" and obj.vertices.shape == (4, 3) and obj.triangles.tolist() == [[0, 1, 2], [1, 3, 2]]
    assert obj.perturbations["barycentric"].tolist() == [[0.34, 0.33, 0.33]]
    assert obj.perturbations["radii"].tolist() == [[0.05, 0.05, 0.05]]


BROKEN = {
    "version 0": (document(version=0), "unknown format version 0"),
    "version -1": (document(version=-1), "unknown format version -1"),
    "version 2": (document(version=2), "unknown format version 2"),
    "format": (document(format="frap"), "field 'format'"),
    "kind": (document(kind="gel"), "field 'kind'"),
    "unknown field": (document(colour="red"), "field 'colour'"),
    "two sources": (document(base_mesh={**SQUARE, "path": "x.obj"}), "give either 'path' or inline 'vertices'"),
    "no source": (document(base_mesh={}), "give either 'path' or inline 'vertices'"),
    "vertices without triangles": (document(base_mesh={"vertices": SQUARE["vertices"]}), "need 'triangles'"),
    "inline solid without tets": (document(kind="solid"), "an inline solid needs 'tetrahedra'"),
    "negative index": (document(base_mesh__triangles=[[0, 1, 2], [1, -3, 2]]), "field 'base_mesh.triangles"),
    "ragged columns": (document(perturbations={**PERTURBATION, "height": [0.0, 0.0]}), "columns differ in length"),
    "patch out of range": (document(perturbations__patch=[2]), "refers to patch 2, outside [0, 2)"),
    "zero radius": (document(perturbations__radii=[[0.05, 0.0, 0.03]]), "has a zero or negative radius"),
    "negative radius": (document(perturbations__radii=[[0.05, 0.04, -0.03]]), "has a zero or negative radius"),
    # the sum rule alone: every entry positive, 1.02 in all
    "barycentric sum 1.02": (document(perturbations__barycentric=[[0.34, 0.34, 0.34]]), "do not sum to 1"),
    "barycentric sum 0.98": (document(perturbations__barycentric=[[0.33, 0.33, 0.32]]), "do not sum to 1"),
    # the sign rule alone: sums to 1 exactly
    "barycentric negative": (document(perturbations__barycentric=[[0.6, 0.5, -0.1]]), "negative or do not sum to 1"),
    "huge height": (document(perturbations__height=[1e6]), "has 'height' 1e+06 m, more than"),
    "huge radius": (document(perturbations__radii=[[0.05, 1e6, 0.03]]), "has 'radii' 1e+06 m, more than"),
    "huge amplitude": (document(perturbations__amplitude=[-1e6]), "has 'amplitude' 1e+06 m, more than"),
    "support leaves its prism": (document(perturbations__radii=[[0.5, 0.04, 0.03]]), "leaves its patch's prism"),
    "degenerate patch": (document(base_mesh={"vertices": [[0, 0, 0], [1, 0, 0], [2, 0, 0]],
                                             "triangles": [[0, 1, 2]]}, perturbations={}), "degenerate"),
    "material field": (document(material={"youngs_modulus": 1e5, "colour": 1}), "'material.colour' is not"),
    "material value": (document(material={"youngs_modulus": -1e5}), "youngs_modulus"),
}


@pytest.mark.parametrize("case", list(BROKEN), ids=list(BROKEN))
def test_each_rule_refuses_its_own_case(tmp_path, case):
    doc, expected = BROKEN[case]
    with pytest.raises(FrepdInputError) as err:
        load(tmp_path, doc)
    message = str(err.value)
    assert expected in message and "case.frep" in message and "\n" not in message, message


def test_the_sum_rule_tolerates_rounding_only(tmp_path):
    """1e-12 off a sum of 1 is rounding and loads; 1e-6 is not."""
    load(tmp_path, document(perturbations__barycentric=[[0.34, 0.33, 0.33 + 1e-12]]))
    with pytest.raises(FrepdInputError, match="do not sum to 1"):
        load(tmp_path, document(perturbations__barycentric=[[0.34, 0.33, 0.33 + 1e-6]]))


BEAM = {"name": "beam", "source": "beam", "material": {"youngs_modulus": 2e5}}
BROKEN_SCENES = {  # overrides of the bundled beam-twist scene, each breaking one rule of the scene schema
    "dt not dividing a frame": ({"simulation.dt": 0.007}, "simulation: dt = 0.007 s does not divide a frame"),
    "dt of zero steps": ({"simulation.dt": 0.1}, "does not divide a frame"),
    "E and stiffness": ({"objects.0.material.stiffness": 1e5}, "give exactly one of 'youngs_modulus' or 'stiffness'"),
    "neither E nor stiffness": ({"objects.0.material": {"density": 500}},
                                "give exactly one of 'youngs_modulus' or 'stiffness'"),
    "per_patch and count": ({"objects.0.perturbations": {"per_patch": 1, "count": 3}},
                            "give exactly one of 'per_patch' or 'count'"),
    "region of two kinds": ({"objects.0.pins.0.region": {"box": [[0, 0, 0], [1, 1, 1]],
                                                         "sphere": {"center": [0, 0, 0], "radius": 0.1}}},
                            "give exactly one of 'box', 'sphere' or 'indices'"),
    "key times repeating": ({"objects.0.handles.0.keys": [{"t": 1.0}, {"t": 1.0}]}, "key times 't' must increase"),
    "key times decreasing": ({"objects.0.handles.0.keys": [{"t": 1.0}, {"t": 0.5}]}, "key times 't' must increase"),
    "eye without target": ({"camera.eye": [1, 1, 1]}, "give both 'eye' and 'target'"),
    "repeated object names": ({"objects": [BEAM, BEAM]}, "object names must be unique"),
    "unknown key": ({"simulation.fpss": 3}, "unknown key 'fpss'; did you mean 'fps'?"),
    "name with a slash": ({"objects.0.name": "a/b"}, "objects.0.name: string should match pattern"),
}


@pytest.mark.parametrize("case", list(BROKEN_SCENES), ids=list(BROKEN_SCENES))
def test_each_scene_rule_refuses_its_own_case(case):
    overrides, expected = BROKEN_SCENES[case]
    with pytest.raises(FrepdInputError) as err:
        load_scene("beam-twist", overrides)
    message = str(err.value)
    assert message.startswith("beam-twist: ") and expected in message and "\n" not in message, message


def test_a_dividing_dt_sets_the_substeps():
    assert load_scene("beam-twist", {"simulation.dt": 1 / 90}).simulation.substeps == 3
    assert load_scene("beam-twist", {"simulation.dt": 1 / 30}).simulation.substeps == 1
    assert load_scene("beam-twist").simulation.substeps == 2
