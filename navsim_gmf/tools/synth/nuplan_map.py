"""Writes the synthetic road map as nuPlan GPKG maps (`NUPLAN_MAPS_ROOT`) for nuplan-devkit / NAVSIM.

Layout: `<root>/nuplan-maps-v1.0.json` and `<root>/<location>/<MAP_FILE_VERSION>/map.gpkg` for all four
NAVSIM locations (nuplan's GPKGMapsDB opens every location on start-up). Each location gets the same
grid, shifted to that location's UTM origin, in that location's UTM CRS. Vector layers carry the columns
nuplan's NuPlanMap and NAVSIM's PDM code read (see docs/synth.md); fids are unique across layers and
every referencing column is an integer. Raster tables `drivable_area`, `intersection` and `walkway`
(PNG tiles) make `get_raster_map_layer` work (nuplan needs >= 2 raster tables to list subdatasets).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
from shapely import affinity
from shapely.geometry import LineString

from navsim_gmf.common.atomic import atomic_directory
from navsim_gmf.tools.synth.roadmap import MAP_LOCATION_EPSG, MAP_LOCATION_ORIGINS, STOP_SIGN_TYPE, RoadMap
from navsim_gmf.common.validation import reject_non_finite

NUPLAN_MAP_VERSION = "nuplan-maps-v1.0"  # NAVSIM hard-codes this version string
MAP_FILE_VERSION = "synth-1.0"  # folder between the location and map.gpkg
RASTER_LAYERS = ("drivable_area", "intersection", "walkway")
RASTER_MARGIN_M = 20.0
FID_OFFSET_DERIVED = 1_000_000  # fids of derived rows (connector polygons, baselines) start above the map's


@dataclass
class GpkgConfig:
    """Options of the GPKG writer."""

    raster_resolution_m: float = 0.5  # metres per pixel of the raster layers
    write_rasters: bool = True  # raster tables are unused by NAVSIM; tests may skip them for speed

    def __post_init__(self) -> None:
        reject_non_finite(self)
        if self.raster_resolution_m <= 0:
            raise ValueError(f"raster_resolution_m must be > 0, got {self.raster_resolution_m}")


def _shift(geometry, origin):
    return affinity.translate(geometry, xoff=origin[0], yoff=origin[1])


def map_layer_frames(road_map: RoadMap, origin) -> Dict[str, tuple]:
    """GeoDataFrame-ready content per vector layer: {layer: (columns dict, global geometries)}."""
    shift = lambda g: _shift(g, origin)  # noqa: E731
    limit = road_map.config.speed_limit_mps
    layers: Dict[str, tuple] = {}
    lanes = list(road_map.lanes.values())
    layers["lanes_polygons"] = ({
        "fid": [l.fid for l in lanes], "lane_fid": [l.fid for l in lanes],
        "lane_group_fid": [l.lane_group_fid for l in lanes], "lane_index": [l.lane_index for l in lanes],
        "speed_limit_mps": [limit] * len(lanes),
        "left_boundary_fid": [l.left_boundary_fid for l in lanes],
        "right_boundary_fid": [l.right_boundary_fid for l in lanes],
    }, [shift(l.polygon) for l in lanes])
    groups = list(road_map.lane_groups.values())
    layers["lane_groups_polygons"] = ({"fid": [g.fid for g in groups],
                                       "road_segment_fid": [g.road_segment_fid for g in groups]},
                                      [shift(g.polygon) for g in groups])
    conns = list(road_map.connectors.values())
    layers["lane_connectors"] = ({
        "fid": [c.fid for c in conns], "exit_lane_fid": [c.exit_lane_fid for c in conns],
        "entry_lane_fid": [c.entry_lane_fid for c in conns],
        "lane_group_connector_fid": [c.lane_group_connector_fid for c in conns],
        "speed_limit_mps": [limit] * len(conns), "traffic_light_stop_line_fids": [""] * len(conns),
    }, [shift(LineString(c.baseline)) for c in conns])
    layers["gen_lane_connectors_scaled_width_polygons"] = ({
        "fid": [FID_OFFSET_DERIVED + k for k in range(len(conns))],
        "lane_connector_fid": [c.fid for c in conns],
        "left_boundary_fid": [c.left_boundary_fid for c in conns],
        "right_boundary_fid": [c.right_boundary_fid for c in conns],
    }, [shift(c.polygon) for c in conns])
    lgcs = list(road_map.lane_group_connectors.values())
    layers["lane_group_connectors"] = ({
        "fid": [g.fid for g in lgcs], "from_lane_group_fid": [g.from_lane_group_fid for g in lgcs],
        "to_lane_group_fid": [g.to_lane_group_fid for g in lgcs],
        "intersection_fid": [g.intersection_fid for g in lgcs],
    }, [shift(g.polygon) for g in lgcs])
    base_start = FID_OFFSET_DERIVED * 2
    layers["baseline_paths"] = ({
        "fid": [base_start + k for k in range(len(lanes) + len(conns))],
        "lane_fid": [float(l.fid) for l in lanes] + [np.nan] * len(conns),
        "lane_connector_fid": [np.nan] * len(lanes) + [float(c.fid) for c in conns],
    }, [shift(LineString(l.baseline)) for l in lanes] + [shift(LineString(c.baseline)) for c in conns])
    bounds = list(road_map.boundaries.items())
    layers["boundaries"] = ({"fid": [f for f, _ in bounds], "boundary_type_fid": [t for _, (_, t) in bounds]},
                            [shift(line) for _, (line, _) in bounds])
    for name, items in (("intersections", road_map.intersections), ("crosswalks", road_map.crosswalks),
                        ("walkways", road_map.walkways), ("carpark_areas", road_map.carpark_areas),
                        ("road_segments", road_map.road_segments),
                        ("generic_drivable_areas", road_map.generic_drivable_areas)):
        layers[name] = ({"fid": list(items)}, [shift(p) for p in items.values()])
    stops = list(road_map.stop_polygons.items())
    layers["stop_polygons"] = ({"fid": [f for f, _ in stops], "stop_polygon_type_fid": [STOP_SIGN_TYPE] * len(stops),
                                "lane_fid": [lane for _, (_, lane) in stops]},
                               [shift(p) for _, (p, _) in stops])
    return layers


def _rasterize_layers(road_map: RoadMap, origin, resolution: float):
    from rasterio import features
    from rasterio.transform import from_origin
    from shapely.ops import unary_union

    everything = unary_union([g.polygon for g in road_map.lane_groups.values()]
                             + list(road_map.intersections.values()) + list(road_map.walkways.values()))
    x0, y0, x1, y1 = everything.bounds
    x0, y0 = x0 + origin[0] - RASTER_MARGIN_M, y0 + origin[1] - RASTER_MARGIN_M
    x1, y1 = x1 + origin[0] + RASTER_MARGIN_M, y1 + origin[1] + RASTER_MARGIN_M
    width, height = int(np.ceil((x1 - x0) / resolution)), int(np.ceil((y1 - y0) / resolution))
    transform = from_origin(x0, y1, resolution, resolution)
    sources = {
        "drivable_area": [g.polygon for g in road_map.lane_groups.values()]
        + list(road_map.intersections.values()) + list(road_map.generic_drivable_areas.values())
        + list(road_map.carpark_areas.values()),
        "intersection": list(road_map.intersections.values()),
        "walkway": list(road_map.walkways.values()),
    }
    rasters = {}
    for name in RASTER_LAYERS:
        shapes = [(_shift(p, origin), 1) for p in sources[name]]
        rasters[name] = features.rasterize(shapes, out_shape=(height, width), transform=transform,
                                           fill=0, dtype="uint8")
    # spatial -> pixel: column = (x - x0) / res, row = (y1 - y) / res
    matrix = [[1.0 / resolution, 0.0, 0.0, -x0 / resolution], [0.0, -1.0 / resolution, 0.0, y1 / resolution],
              [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    return rasters, transform, matrix


def write_location_gpkg(road_map: RoadMap, location: str, path: Path, config: GpkgConfig) -> Dict:
    """Writes one location's map.gpkg; returns its json entry."""
    import geopandas as gpd
    import pandas as pd
    import pyogrio

    if location not in MAP_LOCATION_ORIGINS:
        raise ValueError(f"unknown location {location!r}; expected one of {sorted(MAP_LOCATION_ORIGINS)}")
    # one SQLite commit per layer otherwise waits for fsync: most of the write time on slow disks
    pyogrio.set_gdal_config_options({"OGR_SQLITE_SYNCHRONOUS": "OFF"})
    origin = MAP_LOCATION_ORIGINS[location]
    crs = f"EPSG:{MAP_LOCATION_EPSG[location]}"
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        path.unlink()
    for layer, (columns, geometries) in map_layer_frames(road_map, origin).items():
        frame = gpd.GeoDataFrame(columns, geometry=geometries, crs=crs)
        for column in columns:  # nuplan looks ids up as str(int): float columns would break that
            nullable = layer == "baseline_paths" and column != "fid"
            if (column.endswith("fid") or column == "lane_index") and not nullable:
                frame[column] = frame[column].astype(np.int64)
        pyogrio.write_dataframe(frame, str(path), layer=layer, driver="GPKG")
    meta = pd.DataFrame({"key": ["projectedCoordSystem", "version"], "value": [crs, MAP_FILE_VERSION]})
    pyogrio.write_dataframe(meta, str(path), layer="meta", driver="GPKG")
    entry: Dict = {"version": MAP_FILE_VERSION, "layers": {}}
    if config.write_rasters:
        import rasterio

        rasters, transform, matrix = _rasterize_layers(road_map, origin, config.raster_resolution_m)
        for name, data in rasters.items():
            with rasterio.open(str(path), "w", driver="GPKG", width=data.shape[1], height=data.shape[0], count=1,
                               dtype="uint8", crs=crs, transform=transform, RASTER_TABLE=name,
                               APPEND_SUBDATASET="YES", TILE_FORMAT="PNG") as dst:
                dst.write(data, 1)
            entry["layers"][name] = {"transform_matrix": matrix, "shape": list(data.shape), "precision":
                                     config.raster_resolution_m}
    return entry


def write_nuplan_maps(road_map: RoadMap, maps_root: Path, config: Optional[GpkgConfig] = None,
                      locations: Optional[List[str]] = None) -> Path:
    """Writes all locations' GPKGs and the version json under `maps_root`; returns `maps_root`.

    Built in a temporary folder that replaces `maps_root` at the end: an interrupted run never
    leaves a partial GPKG where a reader looks.
    """
    config = config or GpkgConfig()
    maps_root = Path(maps_root)
    with atomic_directory(maps_root) as building:
        meta = {}
        for location in locations or sorted(MAP_LOCATION_ORIGINS):
            gpkg = building / location / MAP_FILE_VERSION / "map.gpkg"
            meta[location] = write_location_gpkg(road_map, location, gpkg, config)
        (building / f"{NUPLAN_MAP_VERSION}.json").write_text(json.dumps(meta, indent=1))
    return maps_root


def gpkg_path(maps_root: Path, location: str) -> Path:
    return Path(maps_root) / location / MAP_FILE_VERSION / "map.gpkg"
