"""Bodies crossing at a stored state: free-surface vertices inside another body."""

import numpy as np
import pytest

from cemgran.loading import StateFields, body_crossings, junction_void_angles
from cemgran.meshing import BOND_TAG0


def state(xy, tri, label, region) -> StateFields:
    """A stored state of these vertices (mm), triangles, vertex labels and regions, its
    fields zero."""
    z = np.zeros((len(tri), 3))
    return StateFields(strain=0.0, vertices=np.array(xy, dtype=float),
                       vertex_label=np.array(label), triangles=np.array(tri),
                       region=np.array(region), damage=z, eps_p=z,
                       stress=np.zeros((len(tri), 3, 4)), bond_damage=np.zeros(1),
                       bond_eps_p_max=np.zeros(1), bond_d_max=np.zeros(1))


def two_squares(offset: float, right_label: int = 6) -> StateFields:
    """A bead [0, 1]² and a bond [1 + offset, 2] × [0.2, 0.8] (mm): with a negative offset
    the bond's left vertices lie -offset inside the bead, next to its right side."""
    xy = [[0, 0], [1, 0], [1, 1], [0, 1],
          [1 + offset, 0.2], [2, 0.2], [2, 0.8], [1 + offset, 0.8]]
    label = np.full(8, 6)
    label[[4, 7]] = right_label
    return state(xy, [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]], label,
                 [1, 1, BOND_TAG0, BOND_TAG0])


def test_vertices_inside_another_body_are_found_with_their_depth():
    found = body_crossings(two_squares(-2e-3))
    assert len(found) == 2
    assert {(c.region, c.other) for c in found} == {(BOND_TAG0, 1)}
    assert sorted((c.x, c.y) for c in found) == [(0.998, 0.2), (0.998, 0.8)]
    assert [c.depth for c in found] == pytest.approx([2e-3, 2e-3])


@pytest.mark.parametrize("offset, label", [(2e-3, 6), (0.0, 6), (-5e-6, 6), (-2e-3, 0)])
def test_no_crossing_apart_touching_within_round_off_or_not_on_a_free_surface(offset, label):
    """Apart, touching, 5 nm inside (below CROSSING_DEPTH_MM), or inner vertices."""
    assert body_crossings(two_squares(offset, label)) == []


@pytest.mark.parametrize("cement_deg", [35.0, 120.0, 175.0])
def test_the_void_at_a_junction_is_what_the_bead_and_the_cement_leave(cement_deg):
    """A bead's triangle (J, A, B) with 90° at J = (0, 0) and a bond's (J, A, C) with
    ``cement_deg`` at J, sharing the interface J–A: J's void is 270° less the wedge, A's
    360° less the bead's 45° and the bond's angle at A (by the law of cosines)."""
    c = np.radians(cement_deg)
    xy = [[0, 0], [1, 0], [0, -1], [np.cos(c), np.sin(c)]]
    st = state(xy, [[0, 1, 2], [0, 1, 3]], [5, 5, 6, 6], [1, BOND_TAG0])
    ja, jc = 1.0, 1.0
    ac = np.hypot(np.cos(c) - 1.0, np.sin(c))
    at_a = np.degrees(np.arccos((ja ** 2 + ac ** 2 - jc ** 2) / (2 * ja * ac)))
    assert junction_void_angles(st) == pytest.approx([270.0 - cement_deg, 315.0 - at_a])


def test_an_interface_vertex_closed_by_material_is_no_junction():
    """The centre of a square cut into four triangles, two of the bead and two of the bond,
    is an interface vertex with 360° of material around it; a wall's vertex is left out."""
    xy = [[0.5, 0.5], [0, 0], [1, 0], [1, 1], [0, 1]]
    tri = [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]]
    closed = state(xy, tri, [5, 6, 6, 6, 6], [1, 1, BOND_TAG0, BOND_TAG0])
    assert len(junction_void_angles(closed)) == 0
    st = state(xy[:3], [[0, 1, 2]], [5, 1, 1], [1])           # J on a wall's triangle only
    assert junction_void_angles(st) == pytest.approx([270.0])
    st = state(xy[:3], [[0, 1, 2]], [1, 1, 1], [1])
    assert len(junction_void_angles(st)) == 0
