"""The osso predictor behind the predictor door: registered by its entry point, its inputs
and settings declared, clear errors for inputs it cannot use, the projection label map."""
from __future__ import annotations

import numpy as np
import pytest

from intus.engine.errors import InputError
from intus.engine.predictors import checked_settings, discover, input_specs


def test_the_osso_predictor_is_found_through_its_entry_point_with_its_input_and_settings():
    reg = discover()
    assert "osso" in reg.names() and "osso" not in reg.errors
    pred = reg.get("osso")
    assert [(i.key, i.kind) for i in input_specs(pred)] == [("dxa", "dxa")]
    assert set(pred.outputs) == {"bone_meshes", "joint_centres", "label_map"}
    values = checked_settings(pred, {"refine": "false"})
    assert values["refine"] is False and values["skeleton"] == "learned" and values["model"] is None
    with pytest.raises(InputError):
        checked_settings(pred, {"skeleton": "bogus"})


def test_inputs_without_a_dxa_scan_are_refused_with_a_clear_error(tmp_path):
    from intus.engine.study import Study
    from intus.plugins.osso import OssoPredictor

    pred = OssoPredictor()
    with pytest.raises(InputError, match="needs a DXA scan"):
        pred.predict({}, {})
    with pytest.raises(InputError, match="holds no DXA scan"):
        pred.predict({"dxa": Study(name="mri only")}, {})
    with pytest.raises(InputError, match="needs a DXA scan, not a int"):
        pred.predict({"dxa": 3}, {})


def test_the_projection_label_map_has_one_label_per_bone_group_on_the_dxa_grid():
    from intus.engine.dxa import coronal_geometry
    from intus.engine.mesh import Mesh
    from intus.engine.osso.groups import GROUPS
    from intus.plugins.osso import projection_labelmap

    def box(x0, x1, z0, z1, name):
        v = np.array([[x, y, z] for z in (z0, z1) for y in (-10.0, 10.0) for x in (x0, x1)])
        f = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                      [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
        return Mesh(v, f, name=name)

    geom = coronal_geometry((1.0, 1.0), origin=(0.0, 0.0, 50.0))
    bones = [box(4.5, 10.5, 30.5, 45.5, "r_femur"), box(20.5, 25.5, 10.5, 20.5, "hat_skull"),
             box(30.0, 31.0, 0.0, 1.0, "no_such_bone")]
    lab = projection_labelmap(bones, geom, (50, 40))
    femur, head = GROUPS.index("femur_r") + 1, GROUPS.index("head") + 1
    a = lab.array[0]
    assert (a[5:20, 5:11] == femur).all() and (a[30:40, 21:26] == head).all()  # rows from z = 50 down
    assert set(np.unique(a)) == {0, femur, head}  # a bone of no group is not projected
    assert [x.name for x in lab.table][:4] == ["pelvis", "lumbar", "thorax", "head"]
