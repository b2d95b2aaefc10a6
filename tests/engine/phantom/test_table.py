import numpy as np
import pytest
import trimesh

from intus.engine.body.measure import volume_mm3
from intus.engine.errors import InputError, JobCancelled
from intus.engine.jobs import CancelToken, Progress
from intus.engine.phantom.table import TableSettings, press_on_table
from intus.engine.phantom.voxelize import y_extent

FAST = TableSettings(grid_mm=6.0, gap_mm=6.0, outer=8)


def _body():
    s = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    outer = s.vertices * [150.0, 100.0, 300.0]
    inner = s.vertices * 40.0 + [0.0, 30.0, 0.0]
    return outer, inner, s.faces


def _contact_area(v, f, table_y, side, within=2.0, step=2.0):
    xs = np.arange(-200.0, 200.0, step)
    zs = np.arange(-350.0, 350.0, step)
    lo, hi = y_extent(v, f, xs, zs)
    ext = hi - table_y if side == "posterior" else table_y - lo
    return np.count_nonzero(np.nan_to_num(ext, nan=-1e9) > -within) * step * step, np.nanmax(ext)


@pytest.mark.parametrize("side", ["posterior", "anterior"])
def test_pressing_preserves_volume_and_flattens_the_contact(side):
    outer, inner, f = _body()
    calls = []
    c = press_on_table([outer, inner], outer, f, side=side, depth_mm=15.0, settings=FAST,
                       progress=Progress(lambda fr, m: calls.append(fr)))
    out2, in2 = c.vertices
    for a, b in ((outer, out2), (inner, in2)):
        assert abs(volume_mm3(b, f) / volume_mm3(a, f) - 1) < 0.01
    sign = 1.0 if side == "posterior" else -1.0
    assert c.table_y == pytest.approx(sign * (100.0 - 15.0), abs=0.5)
    # flat: nothing beyond the table (but a residual), and a wide contact patch
    area_after, beyond = _contact_area(out2, f, c.table_y, side)
    assert beyond < 0.2 * 15.0 and c.residual_mm < 3.0
    rigid = outer - [0.0, sign * 15.0, 0.0]  # the same body moved onto the table, not flattened
    area_rigid, _ = _contact_area(rigid, f, c.table_y, side)
    assert area_after > 4 * area_rigid
    # the inside moves with the body but less than the contact surface; lateral spread
    d_out = np.linalg.norm(out2 - outer, axis=1).max()
    d_in = np.linalg.norm(in2 - inner, axis=1).max()
    assert 0.0 < d_in < d_out
    assert out2[:, 0].max() > outer[:, 0].max()
    assert calls and calls[-1] == 1.0
    shift = c.displacement([outer, inner])
    assert np.allclose(shift[0], out2 - outer)


def test_contact_range_and_errors():
    outer, inner, f = _body()
    # only the lower half is carried: the upper half keeps its shape
    c = press_on_table([outer], outer, f, side="posterior", depth_mm=15.0, settings=FAST,
                       contact_z=(-400.0, -100.0))
    moved = np.linalg.norm(c.vertices[0] - outer, axis=1)
    top = outer[:, 2] > 200.0
    low_back = (outer[:, 2] < -150.0) & (outer[:, 2] > -250.0) & (outer[:, 1] > 60.0)
    assert moved[top].max() < 0.25 * moved[low_back].max()
    with pytest.raises(InputError, match="side"):
        press_on_table([outer], outer, f, side="left")
    with pytest.raises(InputError, match="depth"):
        press_on_table([outer], outer, f, depth_mm=-1.0)
    token = CancelToken()
    token.cancel()
    with pytest.raises(JobCancelled):
        press_on_table([outer], outer, f, settings=FAST, cancel=token)
