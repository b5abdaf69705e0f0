"""The eight NAVSIM cameras: intrinsics, extrinsics (sensor2lidar) and a painter's-algorithm renderer.

Camera frame is OpenCV's (x right, y down, z forward). `sensor2lidar_rotation` R and
`sensor2lidar_translation` t map camera coordinates to the LiDAR frame, p_lidar = R p_cam + t, exactly
how NAVSIM's visualisation inverts them; our LiDAR frame is the ego rear-axle frame.

Rendering: sky above the horizon, ground below, then ground polygons (sidewalks, roads, crosswalks) and
lane markings clipped to the near plane, then the faces of boxes sorted far to near (painter's order).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Tuple

import cv2
import numpy as np

from navsim_gmf.common.validation import reject_non_finite
from navsim_gmf.geometry import box_corners_xy

# NAVSIM's camera keys in the logs (lower-cased they become the `Cameras` attributes)
CAMERA_NAMES = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
CAMERA_YAWS_DEG = {"CAM_F0": 0.0, "CAM_L0": 55.0, "CAM_L1": 110.0, "CAM_L2": 150.0,
                   "CAM_R0": -55.0, "CAM_R1": -110.0, "CAM_R2": -150.0, "CAM_B0": 180.0}
NAVSIM_IMAGE_SIZE = (1080, 1920)  # height, width
NUPLAN_FOCAL_AT_1920 = 1545.0  # focal length of nuPlan's front cameras at 1920 px width (about 64 deg HFOV)
NEAR_PLANE_M = 0.3
SKY_RGB = (150, 185, 225)
GRASS_RGB = (80, 110, 60)
ROAD_RGB = (70, 70, 75)
SIDEWALK_RGB = (160, 155, 150)
CROSSWALK_RGB = (215, 215, 210)
MARKING_RGB = {1: (235, 235, 235), 2: (230, 200, 60), 3: (235, 235, 235)}  # by boundary type: white lane
# divider, yellow centre line, white road edge (roadmap.BOUNDARY_TYPE_*)
CLASS_RGB = {"pedestrian": (200, 60, 160), "traffic_cone": (250, 120, 20), "barrier": (220, 30, 30),
             "generic_object": (120, 120, 120), "czone_sign": (250, 200, 0), "bicycle": (30, 200, 200)}
FACE_SHADING = (1.0, 0.85, 0.7, 0.75, 0.9, 0.6)  # per box face, so faces stay distinguishable
BOX_FACES = ((0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (2, 3, 7, 6), (1, 2, 6, 5), (0, 3, 7, 4))
MARKING_THICKNESS_AT_1080 = 3
JPEG_QUALITY = 90


@dataclass
class CameraConfig:
    """Rig of eight cameras mounted around the roof."""

    image_size: Tuple[int, int] = NAVSIM_IMAGE_SIZE  # (height, width); NAVSIM expects 1080 x 1920
    mount_height_m: float = 1.6
    front_offset_m: float = 1.6  # forward position of the front camera relative to the rear axle
    ring_radius_m: float = 0.9  # other cameras sit on a ring around (front_offset - radius)
    pitch_deg: float = 0.0  # level cameras: the horizon is the principal row
    render_radius_m: float = 90.0  # map elements and boxes farther away are not drawn

    def __post_init__(self) -> None:
        reject_non_finite(self)
        h, w = self.image_size
        if h < 8 or w < 8:
            raise ValueError(f"image_size must be at least 8 x 8, got {self.image_size}")
        if self.mount_height_m <= 0 or self.render_radius_m <= 0 or self.ring_radius_m < 0:
            raise ValueError("mount_height_m, render_radius_m must be > 0 and ring_radius_m >= 0")
        if not -30.0 <= self.pitch_deg <= 30.0:
            raise ValueError("pitch_deg must be within [-30, 30]")


@dataclass
class CameraModel:
    name: str
    intrinsics: np.ndarray  # (3, 3)
    sensor2lidar_rotation: np.ndarray  # (3, 3)
    sensor2lidar_translation: np.ndarray  # (3,)
    distortion: np.ndarray  # (5,) zeros: pinhole
    image_size: Tuple[int, int]


def build_camera_rig(config: CameraConfig) -> Dict[str, CameraModel]:
    h, w = config.image_size
    focal = NUPLAN_FOCAL_AT_1920 * w / NAVSIM_IMAGE_SIZE[1]
    intrinsics = np.array([[focal, 0.0, w / 2], [0.0, focal, h / 2], [0.0, 0.0, 1.0]])
    pitch = np.deg2rad(config.pitch_deg)
    rig = {}
    for name in CAMERA_NAMES:
        yaw = np.deg2rad(CAMERA_YAWS_DEG[name])
        forward = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), -np.sin(pitch)])
        right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
        down = np.cross(forward, right)
        rotation = np.stack([right, down, forward], axis=1)
        if name == "CAM_F0":
            position = np.array([config.front_offset_m, 0.0, config.mount_height_m])
        else:
            centre = config.front_offset_m - config.ring_radius_m
            position = np.array([centre + config.ring_radius_m * np.cos(yaw),
                                 config.ring_radius_m * np.sin(yaw), config.mount_height_m])
        rig[name] = CameraModel(name, intrinsics.copy(), rotation, position, np.zeros(5), (h, w))
    return rig


def lidar_to_camera(camera: CameraModel, points: np.ndarray) -> np.ndarray:
    """(N, 3) LiDAR/ego-frame points -> camera frame (x right, y down, z forward)."""
    return (points - camera.sensor2lidar_translation) @ camera.sensor2lidar_rotation


def project_points(camera: CameraModel, points: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) of ego-frame points and a mask of those in front of the camera."""
    cam = lidar_to_camera(camera, points)
    in_front = cam[:, 2] > NEAR_PLANE_M
    uvw = cam @ camera.intrinsics.T
    uv = uvw[:, :2] / np.maximum(uvw[:, 2:3], NEAR_PLANE_M)
    return uv, in_front


def clip_polygon_near(cam_points: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (N, 3) against z >= NEAR_PLANE_M."""
    if cam_points.shape[0] == 0 or cam_points[:, 2].min() >= NEAR_PLANE_M:
        return cam_points
    if cam_points[:, 2].max() < NEAR_PLANE_M:
        return cam_points[:0]
    out = []
    prev = cam_points[-1]
    prev_in = prev[2] >= NEAR_PLANE_M
    for cur in cam_points:
        cur_in = cur[2] >= NEAR_PLANE_M
        if cur_in != prev_in:
            t = (NEAR_PLANE_M - prev[2]) / (cur[2] - prev[2])
            out.append(prev + t * (cur - prev))
        if cur_in:
            out.append(cur)
        prev, prev_in = cur, cur_in
    return np.array(out).reshape(-1, 3)


def _to_pixels(camera: CameraModel, cam_points: np.ndarray) -> np.ndarray:
    uvw = cam_points @ camera.intrinsics.T
    return uvw[:, :2] / uvw[:, 2:3]


# pixel coordinates are clamped before cv2 (which takes int32) so far-off vertices cannot overflow
PIXEL_CLAMP = 1.0e5


def _fill(image: np.ndarray, camera: CameraModel, cam_polygon: np.ndarray, rgb) -> None:
    clipped = clip_polygon_near(cam_polygon)
    if clipped.shape[0] < 3:
        return
    uv = np.clip(_to_pixels(camera, clipped), -PIXEL_CLAMP, PIXEL_CLAMP)
    cv2.fillPoly(image, [np.round(uv).astype(np.int32)], rgb, lineType=cv2.LINE_AA)


@dataclass
class GroundScene:
    """Ego-frame ground geometry (z = 0) and boxes to draw for one frame."""

    walkways: List[np.ndarray]  # polygons (K, 2)
    roads: List[np.ndarray]
    crosswalks: List[np.ndarray]
    markings: List[Tuple[np.ndarray, int]]  # polylines (K, 2) with boundary type
    boxes: np.ndarray  # (M, 7) ego frame
    box_colors: List[Tuple[int, int, int]]


def box_corners(box: np.ndarray) -> np.ndarray:
    """8 corners (8, 3) of [x, y, z, l, w, h, heading]: bottom face 0-3, top face 4-7."""
    x, y, z, length, width, height, heading = box
    xy = box_corners_xy(x, y, heading, length, width)
    bottom = np.column_stack([xy, np.full(4, z - height / 2)])
    top = np.column_stack([xy, np.full(4, z + height / 2)])
    return np.concatenate([bottom, top])


def render_camera(camera: CameraModel, scene: GroundScene) -> np.ndarray:
    """RGB uint8 (H, W, 3) image of the scene."""
    h, w = camera.image_size
    image = np.empty((h, w, 3), dtype=np.uint8)
    image[:] = GRASS_RGB
    # horizon: where the camera's forward ray direction, flattened, meets the image
    horizon_dir = camera.sensor2lidar_rotation[:, 2].copy()
    horizon_dir[2] = 0.0
    far = lidar_to_camera(camera, camera.sensor2lidar_translation[None] + 1e4 * horizon_dir[None])[0]
    horizon_row = int(np.clip(_to_pixels(camera, far[None])[0, 1], 0, h)) if far[2] > 0 else h // 2
    image[:horizon_row] = SKY_RGB
    for polygons, rgb in ((scene.walkways, SIDEWALK_RGB), (scene.roads, ROAD_RGB), (scene.crosswalks, CROSSWALK_RGB)):
        for polygon in polygons:
            pts = np.column_stack([polygon, np.zeros(len(polygon))])
            _fill(image, camera, lidar_to_camera(camera, pts), rgb)
    thickness = max(1, int(round(MARKING_THICKNESS_AT_1080 * h / NAVSIM_IMAGE_SIZE[0])))
    for line, kind in scene.markings:
        cam = lidar_to_camera(camera, np.column_stack([line, np.zeros(len(line))]))
        a, b = cam[:-1], cam[1:]
        keep = (a[:, 2] >= NEAR_PLANE_M) | (b[:, 2] >= NEAR_PLANE_M)
        for p, q in zip(a[keep], b[keep]):
            segment = clip_polygon_near(np.stack([p, q]))
            if segment.shape[0] < 2:
                continue
            uv = np.round(np.clip(_to_pixels(camera, segment[:2]), -PIXEL_CLAMP, PIXEL_CLAMP)).astype(np.int32)
            cv2.line(image, tuple(int(v) for v in uv[0]), tuple(int(v) for v in uv[1]),
                     MARKING_RGB.get(kind, MARKING_RGB[1]), thickness, lineType=cv2.LINE_AA)
    faces = []
    for box, rgb in zip(scene.boxes, scene.box_colors):
        corners = lidar_to_camera(camera, box_corners(box))
        if corners[:, 2].max() < NEAR_PLANE_M:
            continue
        for face_index, face in enumerate(BOX_FACES):
            pts = corners[list(face)]
            shade = FACE_SHADING[face_index]
            faces.append((float(np.linalg.norm(pts.mean(0))), pts, tuple(int(c * shade) for c in rgb)))
    for _, pts, rgb in sorted(faces, key=lambda f: -f[0]):
        _fill(image, camera, pts, rgb)
    return image


def encode_jpeg(image: np.ndarray) -> bytes:
    ok, buffer = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
                              [int(cv2.IMWRITE_JPEG_QUALITY), JPEG_QUALITY])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buffer.tobytes()


def decode_jpeg(content: bytes) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(content, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError("not a decodable image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def vehicle_color(track_token: str) -> Tuple[int, int, int]:
    """Stable per-track body colour from the token."""
    value = int(track_token[:6], 16)
    return (60 + value % 180, 60 + (value // 180) % 180, 60 + (value // 32400) % 180)


def class_color(name: str, track_token: str) -> Tuple[int, int, int]:
    return vehicle_color(track_token) if name == "vehicle" else CLASS_RGB.get(name, CLASS_RGB["generic_object"])


