"""Bodies crossing at a stored state: free-surface vertices inside another body."""

import numpy as np
import pytest

from cemgran.loading import StateFields, body_crossings
from cemgran.meshing import BOND_TAG0


def two_squares(offset: float, right_label: int = 6) -> StateFields:
    """A bead [0, 1]² and a bond [1 + offset, 2] × [0.2, 0.8] (mm): with a negative offset
    the bond's left vertices lie -offset inside the bead, next to its right side."""
    xy = np.array([[0, 0], [1, 0], [1, 1], [0, 1],
                   [1 + offset, 0.2], [2, 0.2], [2, 0.8], [1 + offset, 0.8]], dtype=float)
    tri = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    label = np.full(8, 6)
    label[[4, 7]] = right_label
    z = np.zeros((4, 3))
    return StateFields(strain=0.0, vertices=xy, vertex_label=label, triangles=tri,
                       region=np.array([1, 1, BOND_TAG0, BOND_TAG0]), damage=z, eps_p=z,
                       stress=np.zeros((4, 3, 4)), bond_damage=np.zeros(1),
                       bond_eps_p_max=np.zeros(1), bond_d_max=np.zeros(1))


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
