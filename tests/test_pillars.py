"""Tests of navsim_gmf.features.pillars: exact values, reference agreement, NAVSIM parity."""

from __future__ import annotations

import logging
import pickle
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from navsim_gmf.features import pillars
from navsim_gmf.features.pillars import (
    CHANNEL_NAMES_14D,
    PillarConfig,
    compute_pillar_features,
    compute_pillar_features_ref,
    grid_edges,
    normalize_pillar_features,
    num_channels,
    pillar_channel_scales,
    symmetric_eigenvalues_3x3,
)

BACKENDS = [
    pytest.param("numba", marks=pytest.mark.skipif(not pillars.NUMBA_AVAILABLE, reason="no numba")),
    "numpy",
]
F1_MAX_X, F6_MAX_DX, F7_MAX_DY, F8_MAX_DZ = 0, 5, 6, 7
F9_MEAN_I, F10_VAR_I = 8, 9
F_LIN, F_PLAN, F_SPH, F_ANI = 10, 11, 12, 13
# A cell of the default grid: x in [1.0, 1.25), y in [-2.25, -2.0).
CELL_ROW, CELL_COL = 132, 119
CELL_X_CENTRE, CELL_Y_CENTRE = 1.125, -2.125


def cloud(xyz, intensity=None, ring=None, dtype=np.float64) -> np.ndarray:
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    count = xyz.shape[0]
    intensity = np.zeros(count) if intensity is None else np.asarray(intensity, dtype=np.float64)
    ring = np.zeros(count) if ring is None else np.asarray(ring, dtype=np.float64)
    return np.column_stack([xyz, intensity, ring]).astype(dtype)


def random_cloud(
    rng: np.random.Generator, count: int, half_extent: float, dtype=np.float32
) -> np.ndarray:
    """Clustered cloud: pillars with many points, a few with 1-2, some points off the grid."""
    centres = rng.uniform(-half_extent, half_extent, (count // 20, 3))
    centres[:, 2] = rng.uniform(-1.0, 3.0, centres.shape[0])
    spread = rng.uniform(0.01, 0.3, (centres.shape[0], 3))
    members = rng.integers(0, centres.shape[0], count)
    xyz = centres[members] + spread[members] * rng.standard_normal((count, 3))
    stray = rng.uniform(-1.3 * half_extent, 1.3 * half_extent, (count // 10, 3))
    xyz = np.concatenate([xyz, stray])
    total = xyz.shape[0]
    return np.column_stack(
        [xyz, rng.uniform(0, 255, total), rng.integers(0, 32, total), np.zeros(total)]
    ).astype(dtype)


def occupancy(features: np.ndarray) -> np.ndarray:
    return np.any(features != 0, axis=0)


@pytest.fixture(scope="module")
def nuscenes_ego_points(nuscenes_sample: Path) -> np.ndarray:
    """The real sweep in the ego frame, float32 (N, 5), as NAVSIM's lidar_pc.T would be."""
    sweep = next(nuscenes_sample.glob("*LIDAR_TOP*.pcd.bin"))
    points = np.fromfile(sweep, dtype=np.float32).reshape(-1, 5)
    with open(next(nuscenes_sample.glob("*.pkl")), "rb") as handle:
        info = pickle.load(handle)
    lidar2ego = np.asarray(info["data_list"][0]["lidar_points"]["lidar2ego"], dtype=np.float64)
    ego = points.copy()
    ego[:, :3] = (points[:, :3].astype(np.float64) @ lidar2ego[:3, :3].T + lidar2ego[:3, 3]).astype(
        np.float32
    )
    return ego


# ------------------------------------------------------------------------------------------------
# Config
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "overrides, field",
    [
        ({"kind": "16d"}, "kind"),
        ({"backend": "cuda"}, "backend"),
        ({"resolution": 0.0}, "resolution"),
        ({"resolution": 0.3}, "resolution"),  # 64 m is not a whole number of 0.3 m cells
        ({"x_max": -40.0}, "x_max"),
        ({"y_min": 32.0}, "y_max"),
        ({"hist_max_per_pixel": 0}, "hist_max_per_pixel"),
        ({"hist_max_per_pixel": 2.5}, "hist_max_per_pixel"),
        ({"intensity_scale": 0.0}, "intensity_scale"),
        ({"dz_scale": -1.0}, "dz_scale"),
        ({"max_height": float("nan")}, "max_height"),
    ],
)
def test_config_rejects_bad_fields(overrides, field):
    with pytest.raises(ValueError, match=field):
        PillarConfig(**overrides)


def test_config_channels_and_grid():
    assert PillarConfig().grid_shape == (256, 256)
    assert num_channels() == 14 and num_channels(PillarConfig(kind="8d")) == 8
    assert PillarConfig(kind="histogram").num_channels == 1
    assert PillarConfig(kind="histogram", use_ground_plane=True).num_channels == 2
    custom = PillarConfig(x_min=-8, x_max=16, y_min=-4, y_max=4, resolution=0.5)
    assert custom.grid_shape == (48, 16)
    assert PillarConfig().channel_names == CHANNEL_NAMES_14D


def test_numpy_fallback_when_numba_missing(monkeypatch):
    monkeypatch.setattr(pillars, "NUMBA_AVAILABLE", False)
    with pytest.raises(ValueError, match="backend"):
        PillarConfig(backend="numba")
    config = PillarConfig(x_min=-2, x_max=2, y_min=-2, y_max=2)
    assert not config.uses_numba
    points = random_cloud(np.random.default_rng(9), 300, 2.0)
    np.testing.assert_allclose(
        compute_pillar_features(points, config),
        compute_pillar_features_ref(points, config),
        rtol=1e-5,
        atol=1e-6,
    )


@pytest.mark.skipif(not pillars.NUMBA_AVAILABLE, reason="no numba")
def test_auto_backend_uses_numba():
    assert PillarConfig().uses_numba and not PillarConfig(backend="numpy").uses_numba


# ------------------------------------------------------------------------------------------------
# Exact values on hand-made clouds
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("function", [compute_pillar_features, compute_pillar_features_ref])
def test_exact_pooled_and_intensity_features(backend, function):
    points = cloud(
        [[1.05, -2.10, 0.5], [1.20, -2.20, 1.5], [-31.9, 31.9, 2.0]],
        intensity=[10.0, 30.0, 7.0],
        ring=[3.0, 7.0, 1.0],
    )
    features = function(points, PillarConfig(backend=backend), dtype=np.float64)
    assert features.shape == (14, 256, 256) and features.dtype == np.float64
    pillar = features[:, CELL_ROW, CELL_COL]
    expected_pooled = [1.20, -2.10, 1.5, 30.0, 7.0, 1.20 - 1.125, -2.10 + 2.125, 1.5 - 1.0]
    np.testing.assert_allclose(pillar[:8], expected_pooled, rtol=0, atol=1e-12)
    assert pillar[F9_MEAN_I] == pytest.approx(20.0, abs=1e-12)
    assert pillar[F10_VAR_I] == pytest.approx(100.0, abs=1e-12)  # population variance (1/m)
    np.testing.assert_array_equal(pillar[F_LIN:], 0.0)  # 2 points: shape undefined -> 0
    # Row 0 = most negative x (behind), last column = most positive y (left).
    corner = features[:, 0, 255]
    np.testing.assert_allclose(corner[:3], [-31.9, 31.9, 2.0], atol=1e-12)
    assert corner[F8_MAX_DZ] == 0.0  # a single point is its own mean
    assert np.count_nonzero(occupancy(features)) == 2


@pytest.mark.parametrize("backend", BACKENDS)
def test_offsets_relative_to_cell_centre_stay_negative(backend):
    # Both points lie left of and below the centre: max dx, dy are negative, not clipped to 0.
    points = cloud([[1.01, -2.24, -0.3], [1.05, -2.20, -0.1]], intensity=[1.0, 2.0])
    features = compute_pillar_features(points, PillarConfig(backend=backend), dtype=np.float64)
    pillar = features[:, CELL_ROW, CELL_COL]
    assert pillar[F6_MAX_DX] == pytest.approx(1.05 - CELL_X_CENTRE, abs=1e-12)
    assert pillar[F7_MAX_DY] == pytest.approx(-2.20 - CELL_Y_CENTRE, abs=1e-12)
    assert pillar[F6_MAX_DX] < 0 and pillar[F7_MAX_DY] < 0
    assert pillar[2] == pytest.approx(-0.1)  # max of negative heights is negative too
    assert pillar[F8_MAX_DZ] == pytest.approx(0.1, abs=1e-12)


def _lattice_in_plane(origin, axis_a, axis_b, steps):
    axis_a, axis_b = np.asarray(axis_a, float), np.asarray(axis_b, float)
    return np.array([origin + s * axis_a + t * axis_b for s in steps for t in steps])


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("function", [compute_pillar_features, compute_pillar_features_ref])
def test_shape_descriptors_exact(backend, function):
    config = PillarConfig(backend=backend)
    origin = np.array([1.125, -2.125, 0.4])
    # Three collinear points -> rank-1 covariance.
    line = origin + np.outer([-1.0, 0.0, 1.0], [0.04, 0.03, 0.5])
    # Symmetric lattice on a tilted plane spanned by orthonormal axes -> l1 == l2, l3 == 0.
    tilt = np.array([0.0, 0.6, 0.8])
    plane = _lattice_in_plane(origin + [1.0, 0, 0], [1.0, 0, 0], tilt, 0.1 * np.arange(-2, 3) / 2)
    # Cube corners -> isotropic covariance.
    cube = origin + [2.0, 0, 0] + 0.1 * np.array(
        [[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)]
    )
    points = cloud(np.concatenate([line, plane, cube]))
    features = function(points, config, dtype=np.float64)
    shape = features[F_LIN:, [CELL_ROW, CELL_ROW + 4, CELL_ROW + 8], CELL_COL].T
    expected = [[1, 0, 0, 1], [0, 1, 0, 1], [0, 0, 1, 0]]
    np.testing.assert_allclose(shape, expected, atol=1e-7)


@pytest.mark.parametrize("backend", BACKENDS)
def test_degenerate_pillars_get_zero_shape(backend):
    config = PillarConfig(backend=backend)
    identical = cloud([[1.1, -2.1, 0.3]] * 4, intensity=[0.0, 10.0, 20.0, 30.0])
    features = compute_pillar_features(identical, config, dtype=np.float64)[:, CELL_ROW, CELL_COL]
    np.testing.assert_array_equal(features[F_LIN:], 0.0)  # l1 = 0 <= 1e-9
    assert features[F9_MEAN_I] == pytest.approx(15.0)
    assert features[F10_VAR_I] == pytest.approx(125.0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_grid_edges_follow_histogramdd(backend):
    config = PillarConfig(backend=backend, kind="8d")
    points = cloud([[32.0, -32.0, 0.0], [32.01, 0.0, 0.0], [0.0, -32.001, 0.0], [-32.0, 32.0, 0.0]])
    features = compute_pillar_features(points, config, dtype=np.float64)
    # The far edge is closed (x == 32 -> last row), as np.histogramdd counts it; beyond is dropped.
    assert features[F1_MAX_X, 255, 0] == 32.0
    assert features[F6_MAX_DX, 255, 0] == pytest.approx(0.125)
    assert features[1, 0, 255] == 32.0
    assert np.count_nonzero(occupancy(features)) == 2


@pytest.mark.parametrize("backend", BACKENDS)
def test_height_filter_drops_points_at_max_height(backend):
    points = cloud([[1.1, -2.1, 100.0], [1.1, -2.1, 1.0]])
    features = compute_pillar_features(points, PillarConfig(backend=backend), dtype=np.float64)
    assert features[2, CELL_ROW, CELL_COL] == 1.0


# ------------------------------------------------------------------------------------------------
# Reference agreement
# ------------------------------------------------------------------------------------------------

SMALL_GRIDS = [
    dict(x_min=-4.0, x_max=4.0, y_min=-4.0, y_max=4.0, resolution=0.25),
    dict(x_min=-3.0, x_max=6.0, y_min=-4.5, y_max=1.5, resolution=0.3),  # edges not exact in binary
]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("grid", SMALL_GRIDS)
@pytest.mark.parametrize("kind", ["14d", "8d"])
def test_fast_matches_reference_random(backend, grid, kind):
    rng = np.random.default_rng(0)
    config = PillarConfig(kind=kind, backend=backend, **grid)
    for dtype in (np.float32, np.float64):
        points = random_cloud(rng, 2000, 4.0, dtype=dtype)
        fast = compute_pillar_features(points, config, dtype=np.float64)
        ref = compute_pillar_features_ref(points, config, dtype=np.float64)
        np.testing.assert_array_equal(occupancy(fast), occupancy(ref))
        np.testing.assert_allclose(fast, ref, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(
            compute_pillar_features(points, config), ref.astype(np.float32), rtol=1e-5, atol=1e-6
        )


@pytest.mark.parametrize("backend", BACKENDS)
def test_fast_matches_reference_real_sweep(backend, nuscenes_ego_points):
    config = PillarConfig(backend=backend)
    fast = compute_pillar_features(nuscenes_ego_points, config, dtype=np.float64)
    ref = compute_pillar_features_ref(nuscenes_ego_points, config, dtype=np.float64)
    np.testing.assert_array_equal(occupancy(fast), occupancy(ref))
    np.testing.assert_allclose(fast, ref, rtol=1e-9, atol=1e-9)
    fast32 = compute_pillar_features(nuscenes_ego_points, config)
    assert fast32.dtype == np.float32
    np.testing.assert_allclose(fast32, ref, rtol=1e-5, atol=1e-6)


def test_symmetric_eigenvalues_match_eigvalsh():
    rng = np.random.default_rng(1)
    factors = rng.standard_normal((500, 3, 3)) * rng.uniform(1e-4, 10, (500, 1, 1))
    factors[:100, :, 2] = 0.0  # rank <= 2
    factors[100:200, :, 1:] = 0.0  # rank 1
    matrices = factors @ factors.transpose(0, 2, 1)
    matrices[200] = np.eye(3) * 0.7  # triple eigenvalue
    entries = [matrices[:, i, j] for i, j in ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))]
    closed_form = np.stack(symmetric_eigenvalues_3x3(*entries), axis=1)
    reference = np.clip(np.linalg.eigvalsh(matrices)[:, ::-1], 0, None)
    scale = reference[:, :1]
    np.testing.assert_allclose(closed_form / scale, reference / scale, rtol=0, atol=1e-7)


# ------------------------------------------------------------------------------------------------
# Precision
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_tiny_cluster_far_away_keeps_its_covariance(backend):
    # A 1 mm cluster at x = 30 m in float32: sums of raw x^2 in float32 would carry ~1e-4 m^2 of
    # error, 100x its variance; offsets from the cell centre in float64 keep it exact.
    rng = np.random.default_rng(2)
    centre = np.array([30.06, 10.06, 1.2])
    line = centre + np.outer(rng.uniform(-1e-3, 1e-3, 50), [1.0, 0.5, 0.2])
    blob = centre + [0.0, 1.0, 0.0] + rng.standard_normal((200, 3)) * [2e-3, 1e-3, 5e-4]
    points = cloud(np.concatenate([line, blob]), dtype=np.float32)
    config = PillarConfig(backend=backend)
    features = compute_pillar_features(points, config, dtype=np.float64)
    row, col_line, col_blob = 248, 168, 172
    assert features[F_LIN, row, col_line] > 0.999  # float32 rounding of the points is ~2e-6 m
    for col, members in ((col_line, points[:50]), (col_blob, points[50:])):
        xyz = members[:, :3].astype(np.float64)
        eig = np.linalg.eigvalsh(np.cov(xyz.T, bias=True))[::-1]
        expected = [(eig[0] - eig[1]) / eig[0], (eig[1] - eig[2]) / eig[0], eig[2] / eig[0],
                    (eig[0] - eig[2]) / eig[0]]
        np.testing.assert_allclose(features[F_LIN:, row, col], expected, rtol=1e-6, atol=1e-8)


# ------------------------------------------------------------------------------------------------
# Real-data smoke
# ------------------------------------------------------------------------------------------------


def test_real_sweep_plausible(nuscenes_ego_points):
    features = compute_pillar_features(nuscenes_ego_points)
    occupied = occupancy(features)
    # 32k points inside the grid of a 32-beam sweep fill a few thousand 0.25 m pillars.
    assert 3_000 < np.count_nonzero(occupied) < 20_000
    f = features[:, occupied]
    assert np.all(np.abs(f[0:2]) <= 32.0)
    assert f[2].min() > -3.0 and f[2].max() < 30.0  # ego frame: ground near z = 0
    assert f[3].min() >= 0 and f[3].max() <= 255 and f[8].max() <= 255
    assert f[4].min() >= 0 and f[4].max() <= 31 and np.all(f[4] == np.round(f[4]))
    assert np.all(np.abs(f[5:7]) <= 0.125 + 1e-6)
    assert np.all(f[7] >= 0) and np.all(f[9] >= 0)
    assert np.all((f[10:] >= 0) & (f[10:] <= 1 + 1e-6))
    defined = f[10] + f[11] + f[12] > 0
    np.testing.assert_allclose((f[10] + f[11] + f[12])[defined], 1.0, atol=1e-5)
    assert 0.2 < np.mean(defined) < 1.0
    # A 32-beam sweep crosses most 0.25 m pillars with one scan ring: their points lie on an arc,
    # so linearity, not planarity, dominates (docs/pillars.md, "What the shape channels see").
    assert np.median(f[10][defined]) > 0.9 > np.median(f[11][defined])
    assert np.all(features[:, ~occupied] == 0)


# ------------------------------------------------------------------------------------------------
# Histogram: NAVSIM parity and layout
# ------------------------------------------------------------------------------------------------


def navsim_histogram_literal(points: np.ndarray, config: PillarConfig) -> np.ndarray:
    """NAVSIM v1.1 TransFuser's LiDAR feature, written out with np.histogramdd as NAVSIM does."""
    pixels_per_meter = int(round(1.0 / config.resolution))
    x_cells = int(config.x_max - config.x_min) * pixels_per_meter
    y_cells = int(config.y_max - config.y_min) * pixels_per_meter
    x_bins = np.linspace(config.x_min, config.x_max, x_cells + 1)
    y_bins = np.linspace(config.y_min, config.y_max, y_cells + 1)
    xyz = points[:, :3]
    xyz = xyz[xyz[:, 2] < config.max_height]

    def splat(part):
        hist = np.histogramdd(part[:, :2], bins=(x_bins, y_bins))[0]
        hist[hist > config.hist_max_per_pixel] = config.hist_max_per_pixel
        return hist / config.hist_max_per_pixel

    above = splat(xyz[xyz[:, 2] > config.split_height])
    if config.use_ground_plane:
        stacked = np.stack([splat(xyz[xyz[:, 2] <= config.split_height]), above], axis=-1)
    else:
        stacked = np.stack([above], axis=-1)
    return np.transpose(stacked, (2, 0, 1)).astype(np.float32)


def edge_cloud(dtype) -> np.ndarray:
    """Points on, just below and just above cell edges, the grid border and outside it."""
    edges = np.linspace(-32.0, 32.0, 257)
    near = np.concatenate([edges, np.nextafter(edges, -np.inf), np.nextafter(edges, np.inf)])
    rng = np.random.default_rng(3)
    xs, ys = rng.permutation(near), rng.permutation(near)
    z = rng.uniform(-1.0, 2.0, xs.size)
    return cloud(np.column_stack([xs, ys, z]), dtype=dtype)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("ground", [False, True])
def test_histogram_equals_literal_histogramdd(backend, ground, nuscenes_ego_points):
    config = PillarConfig(kind="histogram", use_ground_plane=ground, backend=backend)
    rng = np.random.default_rng(4)
    dense = random_cloud(rng, 20_000, 33.0)
    dense[:, 2] = rng.uniform(-1.0, 1.0, dense.shape[0])  # straddle the 0.2 m split
    for points in (dense, nuscenes_ego_points, edge_cloud(np.float32), edge_cloud(np.float64)):
        expected = navsim_histogram_literal(points, config)
        features = compute_pillar_features(points, config)
        assert features.dtype == np.float32
        np.testing.assert_array_equal(features, expected)
        np.testing.assert_array_equal(compute_pillar_features_ref(points, config), expected)
    assert expected.shape == ((2 if ground else 1), 256, 256)


@pytest.mark.parametrize("backend", BACKENDS)
def test_histogram_non_default_split_clip_and_height(backend):
    config = PillarConfig(
        kind="histogram",
        backend=backend,
        use_ground_plane=True,
        split_height=0.5,
        hist_max_per_pixel=3,
        max_height=1.5,
    )
    rng = np.random.default_rng(8)
    points = random_cloud(rng, 20_000, 33.0)
    points[:, 2] = rng.uniform(-1.0, 2.0, points.shape[0])
    expected = navsim_histogram_literal(points, config)
    assert set(np.unique(expected)) <= {0.0, np.float32(1 / 3), np.float32(2 / 3), 1.0}
    np.testing.assert_array_equal(compute_pillar_features(points, config), expected)
    np.testing.assert_array_equal(compute_pillar_features_ref(points, config), expected)


@pytest.mark.parametrize("backend", BACKENDS)
def test_histogram_equals_literal_on_inexact_edges(backend):
    # 0.3 m is not a binary fraction: np.linspace edges differ from lo + i * res by round-off,
    # and points placed exactly on / next to those edges must still bin like np.histogramdd.
    grid = dict(x_min=-3.0, x_max=6.0, y_min=-4.5, y_max=1.5, resolution=0.3)
    config = PillarConfig(kind="histogram", backend=backend, use_ground_plane=True, **grid)
    x_edges, y_edges = grid_edges(config)
    near_x, near_y = (
        np.concatenate([edges, np.nextafter(edges, -np.inf), np.nextafter(edges, np.inf)])
        for edges in (x_edges, y_edges)
    )
    xs, ys = np.meshgrid(near_x, near_y, indexing="ij")
    points = cloud(np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)]))
    x_bins, y_bins = grid_edges(config)
    expected = np.histogramdd(points[:, :2], bins=(x_bins, y_bins))[0]
    expected = (np.minimum(expected, 5) / 5).astype(np.float32)
    np.testing.assert_array_equal(compute_pillar_features(points, config)[0], expected)
    # The geometric variant bins the same way.
    geometric = PillarConfig(kind="8d", backend=backend, **grid)
    occupied = occupancy(compute_pillar_features(points, geometric))
    np.testing.assert_array_equal(occupied, expected > 0)


@pytest.mark.navsim
def test_histogram_equals_navsim(nuscenes_ego_points):
    pytest.importorskip("navsim")
    from navsim.agents.transfuser.transfuser_config import TransfuserConfig
    from navsim.agents.transfuser.transfuser_features import TransfuserFeatureBuilder
    from navsim.common.dataclasses import Lidar

    rng = np.random.default_rng(5)
    dense = random_cloud(rng, 20_000, 33.0)
    dense[:, 2] = rng.uniform(-1.0, 1.0, dense.shape[0])
    for ground in (False, True):
        navsim_config = TransfuserConfig(use_ground_plane=ground)
        ours = PillarConfig(kind="histogram", use_ground_plane=ground)
        assert (ours.x_min, ours.x_max, ours.y_min, ours.y_max) == (
            navsim_config.lidar_min_x, navsim_config.lidar_max_x,
            navsim_config.lidar_min_y, navsim_config.lidar_max_y)
        assert 1.0 / ours.resolution == navsim_config.pixels_per_meter
        assert ours.max_height == navsim_config.max_height_lidar
        assert ours.split_height == navsim_config.lidar_split_height
        assert ours.hist_max_per_pixel == navsim_config.hist_max_per_pixel
        builder = TransfuserFeatureBuilder(navsim_config)
        for points in (dense, nuscenes_ego_points):
            lidar_pc = np.zeros((6, points.shape[0]), dtype=np.float32)
            lidar_pc[:5] = points[:, :5].T
            agent_input = types.SimpleNamespace(lidars=[Lidar(lidar_pc=lidar_pc)])
            theirs = builder._get_lidar_feature(agent_input).numpy()
            np.testing.assert_array_equal(compute_pillar_features(lidar_pc.T, ours), theirs)


@pytest.mark.parametrize("backend", BACKENDS)
def test_geometric_occupancy_equals_histogram_layout(backend, nuscenes_ego_points):
    histogram = compute_pillar_features(
        nuscenes_ego_points, PillarConfig(kind="histogram", use_ground_plane=True, backend=backend)
    )
    geometric = compute_pillar_features(nuscenes_ego_points, PillarConfig(backend=backend))
    np.testing.assert_array_equal(occupancy(geometric), occupancy(histogram))
    above_only = PillarConfig(kind="histogram", backend=backend)
    above = compute_pillar_features(nuscenes_ego_points, above_only)
    assert np.all(occupancy(geometric)[occupancy(above)])


@pytest.mark.parametrize("backend", BACKENDS)
def test_8d_is_first_8_channels_of_14d(backend, nuscenes_ego_points):
    full = compute_pillar_features(nuscenes_ego_points, PillarConfig(backend=backend))
    pooled = compute_pillar_features(nuscenes_ego_points, PillarConfig(kind="8d", backend=backend))
    assert pooled.shape == (8, 256, 256)
    np.testing.assert_array_equal(pooled, full[:8])


# ------------------------------------------------------------------------------------------------
# Input handling
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(100,), (10, 4), (10, 7), (6, 100), (2, 10, 5)])
@pytest.mark.parametrize("function", [compute_pillar_features, compute_pillar_features_ref])
def test_malformed_points_raise_with_shape(shape, function):
    with pytest.raises(ValueError, match=r"shape \(" + ", ".join(map(str, shape)).rstrip(",")):
        function(np.zeros(shape, dtype=np.float32))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("kind", ["14d", "histogram"])
def test_empty_and_off_grid_clouds_give_zeros(backend, kind):
    config = PillarConfig(kind=kind, backend=backend, use_ground_plane=True)
    off_grid = cloud([[40.0, 0.0, 0.0], [0.0, -33.0, 1.0]])
    for points in (np.zeros((0, 5), np.float32), np.zeros((0, 6)), off_grid):
        features = compute_pillar_features(points, config)
        assert features.shape == (config.num_channels, 256, 256) and features.dtype == np.float32
        assert not features.any()


@pytest.mark.parametrize("backend", BACKENDS)
def test_nonfinite_points_dropped_and_counted(backend, caplog):
    rng = np.random.default_rng(6)
    clean = random_cloud(rng, 500, 4.0)
    dirty = clean.copy()
    dirty[3, 0] = np.nan
    dirty[7, 2] = np.inf
    dirty[11, 3] = np.nan  # intensity: read by the 14-D features, not by the histogram
    dirty[13, 4] = -np.inf
    config = PillarConfig(backend=backend)
    with caplog.at_level(logging.DEBUG, logger=pillars.__name__):
        features = compute_pillar_features(dirty, config)
    assert "dropped 4 non-finite points of 550" in caplog.text
    expected = compute_pillar_features(np.delete(clean, [3, 7, 11, 13], axis=0), config)
    np.testing.assert_array_equal(features, expected)
    np.testing.assert_array_equal(
        compute_pillar_features_ref(dirty, config),
        compute_pillar_features_ref(np.delete(clean, [3, 7, 11, 13], axis=0), config),
    )
    histogram = PillarConfig(kind="histogram", backend=backend, use_ground_plane=True)
    caplog.clear()
    with caplog.at_level(logging.DEBUG, logger=pillars.__name__):
        counts = compute_pillar_features(dirty, histogram)
    assert "dropped 2 non-finite points of 550" in caplog.text
    np.testing.assert_array_equal(
        counts, compute_pillar_features(np.delete(clean, [3, 7], axis=0), histogram)
    )


@pytest.mark.parametrize("backend", BACKENDS)
def test_torch_and_transposed_inputs(backend):
    rng = np.random.default_rng(7)
    points = random_cloud(rng, 1000, 30.0)
    config = PillarConfig(backend=backend)
    expected = compute_pillar_features(points, config)
    from_torch = compute_pillar_features(torch.from_numpy(points), config)
    np.testing.assert_array_equal(from_torch, expected)
    lidar_pc = np.ascontiguousarray(points.T)  # NAVSIM's (6, N) layout, transposed by the caller
    np.testing.assert_array_equal(compute_pillar_features(lidar_pc.T, config), expected)
    np.testing.assert_array_equal(compute_pillar_features(points[:, :5], config), expected)
    ints = np.round(points).astype(np.int32)
    np.testing.assert_allclose(
        compute_pillar_features(ints, config),
        compute_pillar_features(ints.astype(np.float64), config),
    )


# ------------------------------------------------------------------------------------------------
# Normalisation
# ------------------------------------------------------------------------------------------------


def test_normalisation_scales_are_the_documented_ones():
    np.testing.assert_allclose(
        pillar_channel_scales(),
        [32, 32, 8, 255, 63, 0.125, 0.125, 2, 255, 127.5**2, 1, 1, 1, 1],
    )
    np.testing.assert_allclose(
        pillar_channel_scales(PillarConfig(kind="8d", x_min=-16, x_max=48, resolution=0.5)),
        [48, 32, 8, 255, 63, 0.25, 0.25, 2],
    )
    histogram = PillarConfig(kind="histogram", use_ground_plane=True)
    np.testing.assert_array_equal(pillar_channel_scales(histogram), [1, 1])


def test_normalised_real_sweep_lands_in_unit_ranges(nuscenes_ego_points):
    config = PillarConfig()
    raw = compute_pillar_features(nuscenes_ego_points, config)
    normalised = normalize_pillar_features(raw, config)
    assert normalised.dtype == np.float32 and normalised.shape == raw.shape
    scales = pillar_channel_scales(config)[:, None, None]
    np.testing.assert_allclose(normalised * scales, raw, rtol=1e-6)
    occupied = occupancy(raw)
    np.testing.assert_array_equal(occupancy(normalised), occupied)  # no offset: empty stays 0
    f = normalised[:, occupied]
    for channel in (0, 1, 5, 6):
        assert np.abs(f[channel]).max() <= 1.0 + 1e-6
    for channel in (3, 4, 8, 9, 10, 11, 12, 13):
        assert f[channel].min() >= 0.0 and f[channel].max() <= 1.0 + 1e-6
    assert np.percentile(f[2], 99) < 1.0 and np.percentile(f[7], 95) < 1.0
    assert np.percentile(f[2], 1) > -0.2


def test_normalisation_torch_batched_and_bad_shape():
    config = PillarConfig(kind="8d")
    batch = torch.rand(2, 8, 16, 16, dtype=torch.float16)
    normalised = normalize_pillar_features(batch, config)
    assert isinstance(normalised, torch.Tensor) and normalised.dtype == torch.float16
    expected = batch.double() / torch.from_numpy(pillar_channel_scales(config)).view(1, -1, 1, 1)
    torch.testing.assert_close(normalised, expected.half())
    with pytest.raises(ValueError, match="C = 8"):
        normalize_pillar_features(np.zeros((14, 4, 4)), config)
    with pytest.raises(ValueError, match="shape"):
        normalize_pillar_features(np.zeros((8, 4)), config)
