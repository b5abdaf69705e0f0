"""``navsim-gmf visualize``: pictures of one scene of a NAVSIM-format split, with or without a trained agent."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence


from navsim_gmf.features.keys import BEV_SEMANTIC_KEY, CAMERA_FEATURE_KEY, LIDAR_FEATURE_KEY, TRAJECTORY_KEY
from navsim_gmf.visualization import PinholeCamera, PlanArrays, save_pillar_channels, save_sample_figure, to_numpy

# --------------------------------------------------------------------------------------------------
# One sample of a NAVSIM-format split, with or without a trained agent
# --------------------------------------------------------------------------------------------------
PILLARS_SUFFIX = "_pillars"
CONFIG_SUFFIX = ".config.json"
EXIT_OK = 0


def predictions_for_sample(agent: Any, features: Dict[str, Any]) -> PlanArrays:
    """Run ``agent.forward`` on one unbatched feature dict: the plan of that sample (no batch axis)."""
    import torch

    was_training = agent.training
    agent.eval()
    try:
        with torch.no_grad():
            batch = {key: torch.as_tensor(value).unsqueeze(0) for key, value in features.items()}
            output = agent.forward(batch)
    finally:
        agent.train(was_training)
    return PlanArrays(*(array[0] for array in PlanArrays.from_predictions(output)))


def visualize_scene(scene: Any, agent: Any, out: Path, with_predictions: bool = True) -> List[Path]:
    """Summary figure (``out``) and pillar channels (``<out stem>_pillars.png``) of one Scene.

    :param scene: a NAVSIM ``Scene`` or look-alike (synth reader) with a map API.
    :param agent: a ``GMFDriveAgent``; its builders make the features and targets, and with
        ``with_predictions`` its network draws the modes and the plan (anchors are drawn whenever
        the agent has real ones).
    """
    features: Dict[str, Any] = {}
    for builder in agent.get_feature_builders():
        features.update(builder.compute_features(scene.get_agent_input()))
    targets: Dict[str, Any] = {}
    for builder in agent.get_target_builders():
        targets.update(builder.compute_targets(scene))
    config = agent.config
    predicted: Optional[PlanArrays] = predictions_for_sample(agent, features) if with_predictions else None
    anchors = None if predicted is None else predicted.anchors
    if anchors is None and getattr(agent, "anchors_source", "placeholder") != "placeholder":
        anchors = to_numpy(agent.model.planner.anchors)
    current = scene.frames[int(scene.scene_metadata.num_history_frames) - 1]
    cameras = {name: PinholeCamera.from_navsim(getattr(current.cameras, name)) for name in config.features.cameras}
    cameras = dict(zip(("cam_l0", "cam_f0", "cam_r0"), cameras.values()))
    out = Path(out)
    token = getattr(scene.scene_metadata, "initial_token", "")
    paths = [save_sample_figure(
        out, features[CAMERA_FEATURE_KEY], features.get(LIDAR_FEATURE_KEY), targets.get(BEV_SEMANTIC_KEY),
        None if predicted is None else predicted.trajectory, targets.get(TRAJECTORY_KEY),
        None if predicted is None else predicted.modes, None if predicted is None else predicted.mode_scores, anchors, cameras, config.features.camera, title=f"scene {token}")]
    if LIDAR_FEATURE_KEY in features:
        paths.append(save_pillar_channels(to_numpy(features[LIDAR_FEATURE_KEY]), config.features.pillars.channel_names,
                                          out.with_name(out.stem + PILLARS_SUFFIX + out.suffix),
                                          title=f"pillar channels, scene {token}"))
    return paths


def _agent_overrides(config_path: Optional[Path], checkpoint: Optional[Path]) -> Dict[str, Any]:
    from navsim_gmf.tools.presets import preset

    if config_path is None and checkpoint is not None:
        sibling = checkpoint.with_name(checkpoint.stem + CONFIG_SUFFIX)
        config_path = sibling if sibling.is_file() else None
    overrides = json.loads(Path(config_path).read_text()) if config_path is not None else preset("small_cpu")
    anchors_path = overrides.get("anchors_path")
    if anchors_path is None or not Path(anchors_path).is_file():
        # A checkpoint carries its anchors; the built-in set only fills the buffer until it loads.
        overrides.pop("anchors_path", None)
        overrides["use_builtin_anchors"] = checkpoint is not None or bool(overrides.get("use_builtin_anchors"))
    return overrides


def visualize_main(argv: Optional[Sequence[str]] = None) -> int:
    """``navsim-gmf visualize --data DIR --split S --token T [--checkpoint CKPT] [--config JSON] [--out FILE]``."""
    parser = argparse.ArgumentParser(prog="navsim-gmf visualize", description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="root holding navsim_logs/<split>, sensor_blobs/<split>")
    parser.add_argument("--split", required=True)
    parser.add_argument("--token", required=True, help="token of the scene's current frame")
    parser.add_argument("--checkpoint", type=Path, default=None, help="agent state dict (.pt/.ckpt/.safetensors)")
    parser.add_argument("--config", type=Path, default=None,
                        help="JSON GMFDriveConfig overrides (default: <checkpoint stem>.config.json, else small_cpu)")
    parser.add_argument("--maps-root", type=Path, default=None, help="NUPLAN_MAPS_ROOT (default: <data>/maps)")
    parser.add_argument("--out", type=Path, default=None, help="PNG path (default: visualize_<token>.png)")
    args = parser.parse_args(argv)

    from navsim_gmf.agent import GMFDriveAgent
    from navsim_gmf.checkpoint import load_checkpoint
    from navsim_gmf.tools.synth.reader import SynthSceneLoader

    # Every frame with a full window can be the current one: index windows at stride 1.
    loader = SynthSceneLoader(args.data, args.split, maps_root=args.maps_root, frame_interval=1)
    if args.token not in loader.scene_frames:
        parser.error(f"token {args.token} is not the current frame of any scene of {args.split} "
                     f"({len(loader)} scenes, e.g. {loader.tokens[:3]})")
    agent = GMFDriveAgent(_agent_overrides(args.config, args.checkpoint))
    if args.checkpoint is not None:
        load_checkpoint(agent, args.checkpoint, allow_unsafe_pickle=agent.config.allow_unsafe_pickle)
    out = args.out or Path(f"visualize_{args.token}.png")
    paths = visualize_scene(loader.get_scene_from_token(args.token), agent, out, with_predictions=args.checkpoint is not None)
    for path in paths:
        print(f"wrote {path}")
    return EXIT_OK
