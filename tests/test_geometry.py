"""navsim_gmf.geometry: the BEV grid's derived quantities and oriented-box corners."""

import math

import numpy as np
import pytest

from navsim_gmf.features.targets import BOX_HEADING, BOX_LENGTH, BOX_SIZE, BOX_WIDTH, BOX_X, BOX_Y, box_corners
from navsim_gmf.geometry import NAVSIM_GEOMETRY, BEVGeometry, box_corners_xy


def test_box_corners_exact_on_a_quarter_turn():
    # Centre (1, 2), facing +y, 4 m long and 2 m wide: the front is y = 4, the left side x = 0.
    corners = box_corners_xy(1.0, 2.0, math.pi / 2, 4.0, 2.0)
    np.testing.assert_allclose(corners, [[0, 4], [2, 4], [2, 0], [0, 0]], atol=1e-12)


def test_box_corners_broadcast_and_agree_with_the_navsim_raster_corners():
    rng = np.random.default_rng(0)
    # nuPlan's box rows: x, y, z, length, width, height, heading.
    boxes = np.zeros((5, BOX_SIZE))
    boxes[:, [BOX_X, BOX_Y]] = rng.uniform(-20, 20, (5, 2))
    boxes[:, [BOX_LENGTH, BOX_WIDTH]] = rng.uniform(1, 6, (5, 2))
    boxes[:, BOX_HEADING] = rng.uniform(-3, 3, 5)
    corners = box_corners_xy(boxes[:, BOX_X], boxes[:, BOX_Y], boxes[:, BOX_HEADING], boxes[:, BOX_LENGTH], boxes[:, BOX_WIDTH])
    assert corners.shape == (5, 4, 2)
    for box, mine in zip(boxes, corners):
        # The raster's corners (nuPlan order FL, RL, RR, FR, closed) are the same points.
        theirs = box_corners(box)[:4]
        np.testing.assert_allclose(mine[[0, 3, 2, 1]], theirs, atol=1e-9)


def test_navsim_geometry_is_the_centred_32m_grid():
    assert NAVSIM_GEOMETRY.half_extent == 32.0 and NAVSIM_GEOMETRY.is_centred_square
    with pytest.raises(ValueError):
        BEVGeometry(x_min=0.0, x_max=64.0).half_extent
