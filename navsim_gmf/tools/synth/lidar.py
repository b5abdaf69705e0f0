"""Ray-cast LiDAR of the synthetic world and the binary `.pcd` format NAVSIM reads.

NAVSIM v1.1 loads `lidar_path` with nuplan's `LidarPointCloud.from_buffer(bytes, "pcd")`, i.e.
`PointCloud.parse`: an ASCII header of exactly the keys VERSION, FIELDS, SIZE, TYPE, COUNT, WIDTH, HEIGHT,
VIEWPOINT (integers), POINTS, DATA (lines starting with '#' are skipped; `DATA binary` is required; COUNT
must be all 1), then `POINTS` packed little-endian records whose dtype comes from TYPE/SIZE; it returns
the fields x, y, z, intensity, ring, lidar_info as a float32 (6, N) array. Points are in the ego
(rear-axle) frame, the frame of NAVSIM's boxes and of the cameras' sensor2lidar extrinsics.

The sensor is a roof-mounted spinning LiDAR; rays hit the ground plane (z = 0), raised sidewalks
(kerb height) and object boxes (slab test). `intersect_boxes` is the vectorised fast path (azimuth-culled ray/box pairs) and
`intersect_boxes_ref` the per-ray reference.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Callable, Optional, Tuple

import numpy as np

from navsim_gmf.common.validation import reject_non_finite
from navsim_gmf.geometry import box_corners_xy

PCD_FIELDS = ("x", "y", "z", "intensity", "ring", "lidar_info")
PCD_VERSION = "0.7"
PCD_FLOAT_SIZE = 4
NO_HIT = -1
SLAB_EPS = 1e-12  # avoids division by zero for rays parallel to a box face
AZIMUTH_MARGIN_RAD = 1e-6  # widens the azimuth cull so rays grazing a corner are still tested
AZIMUTH_MARGIN_M = 1e-3


@dataclass
class LidarConfig:
    """Multi-beam spinning LiDAR on the roof."""

    num_beams: int = 32  # rings, like nuPlan's Pandar 40/Velodyne 32-class sensors
    elevation_range_deg: Tuple[float, float] = (-25.0, 10.0)  # lowest and highest beam
    azimuth_resolution_deg: float = 0.4  # horizontal step: 900 columns per sweep
    max_range_m: float = 80.0
    mount_xyz_m: Tuple[float, float, float] = (1.3, 0.0, 1.9)  # sensor origin in the ego rear-axle frame
    kerb_height_m: float = 0.15  # sidewalks are raised by this much
    range_noise_std_m: float = 0.02
    dropout_probability: float = 0.02  # random missing returns
    intensity_scale: float = 255.0  # nuPlan stores intensities on a 0..255 scale
    intensity_road: float = 0.08  # reflectivities in [0, 1] before scaling
    intensity_paint: float = 0.6  # lane markings are retro-reflective
    intensity_sidewalk: float = 0.15
    intensity_vehicle: float = 0.35
    intensity_pedestrian: float = 0.2
    intensity_static: float = 0.85  # cones and barriers carry reflective tape
    lidar_id: int = 0  # NAVSIM merges 5 LiDARs (ids 0..4); we simulate one

    def __post_init__(self) -> None:
        reject_non_finite(self)
        if self.num_beams < 1:
            raise ValueError(f"num_beams must be >= 1, got {self.num_beams}")
        lo, hi = self.elevation_range_deg
        if not -90.0 < lo <= hi < 90.0:
            raise ValueError("elevation_range_deg must satisfy -90 < low <= high < 90")
        if not 0.0 < self.azimuth_resolution_deg <= 45.0:
            raise ValueError("azimuth_resolution_deg must be in (0, 45]")
        if self.max_range_m <= 0:
            raise ValueError("max_range_m must be > 0")
        if self.mount_xyz_m[2] <= self.kerb_height_m:
            raise ValueError("mount_xyz_m z must be above kerb_height_m")
        if self.range_noise_std_m < 0 or not 0.0 <= self.dropout_probability < 1.0:
            raise ValueError("range_noise_std_m must be >= 0 and dropout_probability in [0, 1)")


def ray_directions(config: LidarConfig) -> Tuple[np.ndarray, np.ndarray]:
    """Unit ray directions (R, 3) in the ego frame and their ring index (R,)."""
    lo, hi = np.deg2rad(config.elevation_range_deg)
    elevations = np.linspace(lo, hi, config.num_beams)
    num_az = int(round(360.0 / config.azimuth_resolution_deg))
    azimuths = np.arange(num_az) * (2 * np.pi / num_az)
    el, az = np.meshgrid(elevations, azimuths, indexing="ij")
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
    rings = np.repeat(np.arange(config.num_beams), num_az)
    return dirs, rings


def _azimuth_half_spans(origin: np.ndarray, boxes: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Azimuth of each box centre seen from the origin and the half-angle its footprint covers."""
    rel = boxes[:, :2] - origin[None, :2]
    centre_az = np.arctan2(rel[:, 1], rel[:, 0])
    corners = box_corners_xy(rel[:, 0], rel[:, 1], boxes[:, 6], boxes[:, 3], boxes[:, 4])
    corner_az = np.arctan2(corners[..., 1], corners[..., 0])
    half = np.abs(np.angle(np.exp(1j * (corner_az - centre_az[:, None])))).max(1) + AZIMUTH_MARGIN_RAD
    # the origin over (or next to) the footprint: every azimuth may hit
    inside = np.linalg.norm(rel, axis=1) <= 0.5 * np.linalg.norm(boxes[:, 3:5], axis=1) + AZIMUTH_MARGIN_M
    return centre_az, np.where(inside, np.pi, half)


def intersect_boxes(origin: np.ndarray, dirs: np.ndarray, boxes: np.ndarray, max_range: float
                    ) -> Tuple[np.ndarray, np.ndarray]:
    """Nearest entry distance (R,) (inf: none) and box index (R,) (-1: none) of rays against boxes.

    boxes: (M, 7) [x, y, z centre, length, width, height, heading], same frame as origin and dirs.
    Fast path: only (ray, box) pairs whose azimuths overlap are slab-tested.
    """
    num_rays = dirs.shape[0]
    best = np.full(num_rays, np.inf)
    index = np.full(num_rays, NO_HIT, dtype=np.int64)
    if boxes.shape[0] == 0:
        return best, index
    centre_az, half = _azimuth_half_spans(origin, boxes)
    ray_az = np.arctan2(dirs[:, 1], dirs[:, 0])
    candidate = np.abs(np.angle(np.exp(1j * (ray_az[:, None] - centre_az[None, :])))) <= half[None, :]
    ray_ids, box_ids = np.nonzero(candidate)
    if ray_ids.size == 0:
        return best, index
    sel = boxes[box_ids]
    c, s = np.cos(sel[:, 6]), np.sin(sel[:, 6])
    rel = origin[None, :] - sel[:, :3]
    o_local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], -1)
    d = dirs[ray_ids]
    d_local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], -1)
    d_safe = np.where(np.abs(d_local) < SLAB_EPS, SLAB_EPS, d_local)
    half_size = sel[:, 3:6] / 2
    t1 = (-half_size - o_local) / d_safe
    t2 = (half_size - o_local) / d_safe
    t_near = np.minimum(t1, t2).max(-1)
    t_far = np.maximum(t1, t2).min(-1)
    hit = (t_far >= np.maximum(t_near, 0.0)) & (t_near > 0.0) & (t_near <= max_range)
    ray_ids, box_ids, t_near = ray_ids[hit], box_ids[hit], t_near[hit]
    order = np.lexsort((t_near, ray_ids))  # nearest hit first within each ray
    ray_ids, box_ids, t_near = ray_ids[order], box_ids[order], t_near[order]
    first = np.ones(ray_ids.size, dtype=bool)
    first[1:] = ray_ids[1:] != ray_ids[:-1]
    best[ray_ids[first]] = t_near[first]
    index[ray_ids[first]] = box_ids[first]
    return best, index


def intersect_boxes_ref(origin: np.ndarray, dirs: np.ndarray, boxes: np.ndarray, max_range: float
                        ) -> Tuple[np.ndarray, np.ndarray]:
    """Per-ray, per-box reference of `intersect_boxes` (origin outside every box)."""
    best = np.full(dirs.shape[0], np.inf)
    index = np.full(dirs.shape[0], NO_HIT, dtype=np.int64)
    for r, d in enumerate(dirs):
        for m, box in enumerate(boxes):
            c, s = np.cos(box[6]), np.sin(box[6])
            rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
            o_l, d_l = rot @ (origin - box[:3]), rot @ d
            lo, hi = 0.0, max_range
            entry = -np.inf
            inside = True
            for k in range(3):
                h = box[3 + k] / 2
                if abs(d_l[k]) < SLAB_EPS:
                    if abs(o_l[k]) > h:
                        inside = False
                    continue
                ta, tb = sorted(((-h - o_l[k]) / d_l[k], (h - o_l[k]) / d_l[k]))
                entry = max(entry, ta)
                lo, hi = max(lo, ta), min(hi, tb)
            if inside and lo <= hi and entry > 0.0 and entry < best[r]:
                best[r], index[r] = entry, m
    return best, index


def intersect_plane(origin: np.ndarray, dirs: np.ndarray, height: float, max_range: float) -> np.ndarray:
    """Distance (R,) to the horizontal plane z = height (inf where the ray never reaches it)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (height - origin[2]) / dirs[:, 2]
    return np.where((dirs[:, 2] < 0) & (t > 0) & (t <= max_range), t, np.inf)


SurfaceClassifier = Callable[[np.ndarray], Tuple[np.ndarray, np.ndarray]]


def scan(config: LidarConfig, boxes: np.ndarray, box_reflectivity: np.ndarray,
         surface: Optional[SurfaceClassifier], rng: np.random.Generator) -> np.ndarray:
    """One sweep: float32 (6, N) rows x, y, z, intensity, ring, lidar_id in the ego frame.

    boxes: (M, 7) in the ego frame; box_reflectivity: (M,) in [0, 1].
    surface: maps ego-frame ground points (K, 2) to (on_sidewalk, on_paint) boolean masks.
    """
    origin = np.asarray(config.mount_xyz_m, dtype=np.float64)
    dirs, rings = ray_directions(config)
    t_box, box_index = intersect_boxes(origin, dirs, boxes, config.max_range_m)
    t_ground = intersect_plane(origin, dirs, 0.0, config.max_range_m)
    t_kerb = intersect_plane(origin, dirs, config.kerb_height_m, config.max_range_m)
    reflect = np.full(dirs.shape[0], config.intensity_road)
    t_surface = t_ground.copy()
    ground = np.isfinite(t_ground)
    if surface is not None and ground.any():
        # a ray first meets the kerb plane; that is a sidewalk hit when the point lies on a sidewalk
        kerb_pts = origin[None, :2] + t_kerb[ground, None] * dirs[ground, :2]
        on_walk_kerb, _ = surface(kerb_pts)
        ground_pts = origin[None, :2] + t_ground[ground, None] * dirs[ground, :2]
        on_walk_ground, on_paint = surface(ground_pts)
        idx = np.flatnonzero(ground)
        t_surface[idx[on_walk_kerb]] = t_kerb[idx[on_walk_kerb]]
        reflect[idx[on_paint]] = config.intensity_paint
        reflect[idx[on_walk_kerb | on_walk_ground]] = config.intensity_sidewalk
    use_box = t_box < t_surface
    t = np.where(use_box, t_box, t_surface)
    reflect = np.where(use_box, box_reflectivity[np.maximum(box_index, 0)] if len(box_reflectivity) else 0.0,
                       reflect)
    keep = np.isfinite(t) & (rng.random(t.shape[0]) >= config.dropout_probability)
    t = t[keep] + rng.normal(0.0, config.range_noise_std_m, size=int(keep.sum()))
    points = origin[None, :] + t[:, None] * dirs[keep]
    intensity = np.clip(reflect[keep] + rng.normal(0.0, 0.02, size=points.shape[0]), 0.0, 1.0)
    return np.stack([points[:, 0], points[:, 1], points[:, 2], intensity * config.intensity_scale,
                     rings[keep].astype(np.float64), np.full(points.shape[0], float(config.lidar_id))]
                    ).astype(np.float32)


def encode_pcd(points: np.ndarray) -> bytes:
    """(6, N) float array -> binary .pcd bytes that nuplan's PointCloud.parse reads."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[0] != len(PCD_FIELDS):
        raise ValueError(f"points must be (6, N), got {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError("points contain NaN or inf")
    num = points.shape[1]
    count = len(PCD_FIELDS)
    header = (
        f"# .PCD v{PCD_VERSION} - Point Cloud Data file format\n"
        f"VERSION {PCD_VERSION}\n"
        f"FIELDS {' '.join(PCD_FIELDS)}\n"
        f"SIZE {' '.join([str(PCD_FLOAT_SIZE)] * count)}\n"
        f"TYPE {' '.join(['F'] * count)}\n"
        f"COUNT {' '.join(['1'] * count)}\n"
        f"WIDTH {num}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {num}\nDATA binary\n"
    )
    body = np.ascontiguousarray(points.T.astype("<f4")).tobytes()
    return header.encode("ascii") + body


def decode_pcd(content: bytes) -> np.ndarray:
    """Binary .pcd bytes -> float32 (6, N) [x, y, z, intensity, ring, lidar_info], like nuplan's reader."""
    stream = io.BytesIO(content)
    header = {}
    while True:
        line = stream.readline()
        if not line:
            raise ValueError("pcd header has no DATA line")
        text = line.decode("ascii").strip()
        if not text or text.startswith("#"):
            continue
        key, *values = text.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            break
    if header["DATA"] != ["binary"]:
        raise ValueError(f"only binary pcd is supported, got DATA {header['DATA']}")
    kinds = {"F": "f", "I": "i", "U": "u"}
    dtype = np.dtype([(name, "<" + kinds[t] + size) for name, t, size in
                      zip(header["FIELDS"], header["TYPE"], header["SIZE"])])
    num = int(header["POINTS"][0])
    buffer = stream.read(dtype.itemsize * num)
    if len(buffer) != dtype.itemsize * num:
        raise ValueError(f"pcd body truncated: {len(buffer)} of {dtype.itemsize * num} bytes")
    records = np.frombuffer(buffer, dtype=dtype)
    missing = [f for f in PCD_FIELDS if f not in dtype.names]
    if missing:
        raise ValueError(f"pcd lacks fields {missing}")
    return np.stack([records[f].astype(np.float32) for f in PCD_FIELDS])
