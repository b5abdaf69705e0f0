"""Scan orders: exact small examples, permutations, inverses, atrous coverage, gather/scatter."""

from __future__ import annotations

import pytest
import torch

from navsim_gmf.model.fusion.scan_orders import (
    ATROUS_OFFSETS,
    atrous_orders,
    concatenated_order,
    grid_to_sequence,
    grid_to_sequences,
    inverse_order,
    raster_order,
    sequence_to_grid,
    sequences_to_grid,
    zigzag_order,
)

SIZES = [(1, 1), (1, 5), (4, 1), (3, 4), (5, 5), (8, 6)]


def test_exact_orders_on_3x4():
    # Flat index i * 4 + j; lines along x are the columns (row index = x grows along each line).
    assert raster_order(3, 4).tolist() == [0, 4, 8, 1, 5, 9, 2, 6, 10, 3, 7, 11]
    assert zigzag_order(3, 4).tolist() == [0, 4, 8, 9, 5, 1, 2, 6, 10, 11, 7, 3]
    assert raster_order(3, 4, "y").tolist() == list(range(12))
    assert zigzag_order(3, 4, "y").tolist() == [0, 1, 2, 3, 7, 6, 5, 4, 8, 9, 10, 11]


def test_raster_lines_run_forward_from_behind():
    height, width = 5, 3
    order = raster_order(height, width)
    rows, cols = order // width, order % width
    for line in range(width):
        segment = slice(line * height, (line + 1) * height)
        assert rows[segment].tolist() == list(range(height))  # row 0 (behind) to row H-1 (ahead)
        assert cols[segment].tolist() == [line] * height  # one lateral position per line


@pytest.mark.parametrize("height,width", SIZES)
@pytest.mark.parametrize("line_axis", ["x", "y"])
def test_orders_are_permutations_with_exact_inverses(height, width, line_axis):
    for order in (raster_order(height, width, line_axis), zigzag_order(height, width, line_axis)):
        assert order.dtype == torch.long
        assert sorted(order.tolist()) == list(range(height * width))
        inv = inverse_order(order)
        assert torch.equal(order[inv], torch.arange(height * width))
        assert torch.equal(inv[order], torch.arange(height * width))


@pytest.mark.parametrize("height,width", [(3, 4), (6, 5), (8, 8)])
def test_zigzag_steps_are_grid_neighbours(height, width):
    order = zigzag_order(height, width)
    rows, cols = order // width, order % width
    manhattan = (rows[1:] - rows[:-1]).abs() + (cols[1:] - cols[:-1]).abs()
    assert bool((manhattan == 1).all())
    raster = raster_order(height, width)
    rows, cols = raster // width, raster % width
    assert int(((rows[1:] - rows[:-1]).abs() + (cols[1:] - cols[:-1]).abs()).max()) == height  # line wrap


def test_inverse_of_non_permutation_raises():
    with pytest.raises(ValueError, match="permutation"):
        inverse_order(torch.tensor([0, 0, 2]))


def test_atrous_exact_4x4():
    orders = atrous_orders(4, 4)
    assert [o.tolist() for o in orders] == [[0, 8, 2, 10], [1, 3, 9, 11], [14, 6, 12, 4], [15, 13, 7, 5]]
    plain = atrous_orders(4, 4, cross_directions=False)
    assert [o.tolist() for o in plain] == [[0, 8, 2, 10], [1, 9, 3, 11], [4, 12, 6, 14], [5, 13, 7, 15]]


@pytest.mark.parametrize("height,width", [(4, 4), (5, 7), (8, 6), (1, 3)])
def test_atrous_covers_every_cell_once_on_its_own_sub_lattice(height, width):
    orders = atrous_orders(height, width)
    assert sorted(concatenated_order(orders).tolist()) == list(range(height * width))
    for order, (row_offset, col_offset) in zip(orders, ATROUS_OFFSETS):
        assert bool((order // width % 2 == row_offset).all()) and bool((order % width % 2 == col_offset).all())


def test_gather_and_scatter_round_trip():
    torch.manual_seed(0)
    batch, channels, height, width = 2, 3, 4, 5
    x = torch.randn(batch, channels, height, width)
    order = zigzag_order(height, width)
    seq = grid_to_sequence(x, order)
    assert seq.shape == (batch, height * width, channels)
    for t, cell in enumerate(order.tolist()):
        assert torch.equal(seq[:, t], x[:, :, cell // width, cell % width])
    assert torch.equal(sequence_to_grid(seq, order, height, width), x)
    orders = torch.stack([raster_order(height, width), order])
    seqs = grid_to_sequences(x, orders)
    assert seqs.shape == (2, batch, height * width, channels)
    assert torch.equal(seqs[1], seq)
    back = sequences_to_grid(seqs, orders, height, width)
    assert torch.equal(back[0], x) and torch.equal(back[1], x)


def test_gather_rejects_bad_shapes():
    with pytest.raises(ValueError, match="grid"):
        grid_to_sequences(torch.zeros(1, 2, 2, 2), torch.tensor([[0, 9]]))
    with pytest.raises(ValueError, match="orders"):
        sequences_to_grid(torch.zeros(1, 1, 3, 2), torch.tensor([[0, 1, 2]]), 2, 2)
    with pytest.raises(ValueError, match="line_axis"):
        raster_order(2, 2, "z")
