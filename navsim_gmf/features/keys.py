"""The names of the feature and target tensors our builders write (and NAVSIM caches).

The camera, LiDAR and status keys are TransFuser's, so NAVSIM tooling that reads a TransFuser cache
reads ours; the target keys are the names of the predictions trained against them
(``navsim_gmf.model.outputs``). The builder names are the cache folders NAVSIM writes per token.
"""

FEATURE_BUILDER_NAME = "gmf_drive_feature"
TARGET_BUILDER_NAME = "gmf_drive_target"

CAMERA_FEATURE_KEY = "camera_feature"
LIDAR_FEATURE_KEY = "lidar_feature"
STATUS_FEATURE_KEY = "status_feature"
FEATURE_KEYS = (CAMERA_FEATURE_KEY, LIDAR_FEATURE_KEY, STATUS_FEATURE_KEY)

TRAJECTORY_KEY = "trajectory"
AGENT_STATES_KEY = "agent_states"
AGENT_LABELS_KEY = "agent_labels"
BEV_SEMANTIC_KEY = "bev_semantic_map"
TARGET_KEYS = (TRAJECTORY_KEY, AGENT_STATES_KEY, AGENT_LABELS_KEY, BEV_SEMANTIC_KEY)

# The classes of the BEV semantic target, in index order (targets.py rasterises them; the drawing
# code names them in its legend). Here, in a module that imports nothing, so that the drawing code
# names them without reaching targets.py's map layer (navsim_api).
BEV_CLASS_NAMES = ("background", "road", "walkways", "centerline", "static_objects", "vehicles", "pedestrians")
