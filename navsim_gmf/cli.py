"""``navsim-gmf``: the package's command line.

Each subcommand lives in the module that owns the work and is imported only when called, so
``navsim-gmf validate-submission`` starts without loading torch models.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

# subcommand -> (module, function taking argv and returning an exit code, one-line help)
SUBCOMMANDS: Dict[str, Tuple[str, str, str]] = {
    "demo": ("navsim_gmf.demo", "demo_main", "synthetic split -> train GMF-Drive and the SA baseline -> report"),
    "synth": ("navsim_gmf.synth", "synth_main", "write a synthetic NAVSIM-format split with nuPlan maps"),
    "anchors": ("navsim_gmf.cli", "anchors_main", "k-means trajectory anchors from a NAVSIM cache"),
    "visualize": ("navsim_gmf.viz", "visualize_main", "draw pillars, BEV, anchors and predictions for a sample"),
    "validate-submission": ("navsim_gmf.cli", "validate_submission_main", "check a leaderboard submission.pkl"),
    "smoke": ("navsim_gmf.smoke", "smoke_main", "run NAVSIM's own scripts end to end on a synthetic split"),
}

EXIT_OK, EXIT_INVALID = 0, 1


def anchors_main(argv: Optional[Sequence[str]] = None) -> int:
    """``navsim-gmf anchors (--cache DIR | --split navtrain [--data-path DIR]) --out anchors.npy``."""
    from navsim_gmf.model.planner.anchors import (
        DEFAULT_NUM_MODES,
        DEFAULT_NUM_POSES,
        DEFAULT_TARGET_NAME,
        compute_anchors,
        save_anchors,
        trajectories_from_cache,
    )

    parser = argparse.ArgumentParser(prog="navsim-gmf anchors", description=anchors_main.__doc__)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--cache", type=Path,
                        help="NAVSIM dataset cache (run_dataset_caching.py with agent=gmf_drive)")
    source.add_argument("--split", help="NAVSIM train_test_split (e.g. navtrain), read with NAVSIM's SceneLoader")
    parser.add_argument("--data-path", type=Path,
                        help="with --split: navsim_logs/<split> folder (default: from $OPENSCENE_DATA_ROOT)")
    parser.add_argument("--out", type=Path, required=True, help="where to write the (K, 8, 2) .npy")
    parser.add_argument("--modes", type=int, default=DEFAULT_NUM_MODES, help="number of anchors K")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--target-name", default=DEFAULT_TARGET_NAME, help="with --cache: cached target builder name")
    args = parser.parse_args(argv)
    if args.split:
        from navsim_gmf import navsim_api

        trajectories = navsim_api.split_future_trajectories(args.split, args.data_path, DEFAULT_NUM_POSES)
    else:
        if args.data_path:
            parser.error("--data-path goes with --split")
        trajectories = trajectories_from_cache(args.cache, args.target_name)
    anchors = compute_anchors(trajectories, num_modes=args.modes, seed=args.seed)
    save_anchors(args.out, anchors)
    print(f"wrote {anchors.shape[0]} anchors from {len(trajectories)} trajectories to {args.out}")
    print(f"train with: agent.config.anchors_path={args.out.resolve()}")
    return EXIT_OK


def validate_submission_main(argv: Optional[Sequence[str]] = None) -> int:
    """``navsim-gmf validate-submission submission.pkl [--tokens FILE | --split navtest --data-path DIR]``."""
    from navsim_gmf.submission import (
        SubmissionError,
        load_submission,
        read_token_file,
        validate_submission,
    )

    parser = argparse.ArgumentParser(prog="navsim-gmf validate-submission", description=validate_submission_main.__doc__)
    parser.add_argument("submission", type=Path)
    parser.add_argument("--tokens", type=Path, help="file with the split's tokens, one per line")
    parser.add_argument("--split", help="NAVSIM train_test_split name (e.g. navtest); needs NAVSIM")
    parser.add_argument("--data-path", type=Path, help="navsim_logs/<split> folder (default: $OPENSCENE_DATA_ROOT/navsim_logs/test)")
    parser.add_argument("--num-poses", type=int, default=None, help="poses per trajectory (default: from each trajectory)")
    args = parser.parse_args(argv)
    if args.tokens and args.split:
        parser.error("give --tokens or --split, not both")
    try:
        submission = load_submission(args.submission)
    except SubmissionError as error:
        print(f"INVALID: {error}")
        return EXIT_INVALID
    expected: Optional[List[str]] = None
    if args.tokens:
        expected = read_token_file(args.tokens)
    elif args.split:
        from navsim_gmf import navsim_api

        expected = navsim_api.split_tokens(args.split, args.data_path)
    report = validate_submission(submission, expected_tokens=expected, num_poses=args.num_poses)
    print(report.summary())
    return EXIT_OK if report.ok else EXIT_INVALID


def _resolve(name: str) -> Callable[[Sequence[str]], int]:
    module_name, function_name, _ = SUBCOMMANDS[name]
    return getattr(importlib.import_module(module_name), function_name)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of the ``navsim-gmf`` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in SUBCOMMANDS:
        lines = ["usage: navsim-gmf <command> [options]", "", "commands:"]
        lines += [f"  {name:<20} {help_text}" for name, (_, _, help_text) in SUBCOMMANDS.items()]
        print("\n".join(lines))
        if argv and argv[0] not in ("-h", "--help"):
            print(f"\nunknown command {argv[0]!r}", file=sys.stderr)
            return 2
        return EXIT_OK
    return int(_resolve(argv[0])(argv[1:]) or EXIT_OK)


if __name__ == "__main__":
    sys.exit(main())
