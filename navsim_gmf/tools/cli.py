"""``navsim-gmf``: the package's command line.

Each subcommand lives in the module that owns the work and is imported only when called, so
``navsim-gmf validate-submission`` starts without loading torch models.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

# subcommand -> (module, function taking argv and returning an exit code, one-line help)
SUBCOMMANDS: Dict[str, Tuple[str, str, str]] = {
    "demo": ("navsim_gmf.tools.demo", "demo_main", "synthetic split -> train GMF-Drive and the SA baseline -> report"),
    "synth": ("navsim_gmf.tools.synth", "synth_main", "write a synthetic NAVSIM-format split with nuPlan maps"),
    "anchors": ("navsim_gmf.tools.cli", "anchors_main", "k-means trajectory anchors from a NAVSIM cache"),
    "visualize": ("navsim_gmf.tools.visualize", "visualize_main", "draw pillars, BEV, anchors and predictions for a sample"),
    "validate-submission": ("navsim_gmf.tools.cli", "validate_submission_main", "check a leaderboard submission.pkl"),
    "import-checkpoint": ("navsim_gmf.tools.cli", "import_checkpoint_main",
                          "convert DiffusionDrive / NAVSIM TransFuser weights to a GMF-Drive .safetensors"),
    "smoke": ("navsim_gmf.tools.smoke", "smoke_main", "run NAVSIM's own scripts end to end on a synthetic split"),
    "memorise": ("navsim_gmf.tools.memorise", "memorise_main", "does a config memorise a few fixed samples? (planner guard)"),
}

EXIT_OK, EXIT_INVALID, EXIT_USAGE = 0, 1, 2
# 128 + SIGINT, the shell's code for a Ctrl-C.
EXIT_INTERRUPTED = 130
DEBUG_FLAG, VERSION_FLAG = "--debug", "--version"
DEBUG_ENV = "NAVSIM_GMF_DEBUG"
DISTRIBUTION_NAME = "navsim-gmf"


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
    from navsim_gmf.tools.submission import (
        DEFAULT_NUM_POSES,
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
    parser.add_argument("--num-poses", type=_positive_int, default=DEFAULT_NUM_POSES,
                        help=f"poses every trajectory must have (default {DEFAULT_NUM_POSES}: NAVSIM's 4 s at 2 Hz)")
    args = parser.parse_args(argv)
    if args.tokens and args.split:
        parser.error("give --tokens or --split, not both")
    if not args.submission.is_file():
        raise FileNotFoundError(f"submission file not found: {args.submission}")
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


def import_checkpoint_main(argv: Optional[Sequence[str]] = None) -> int:
    """``navsim-gmf import-checkpoint --from diffusiondrive|transfuser SRC --out DST.safetensors``."""
    from navsim_gmf.checkpoint import IMPORT_SOURCES, SOURCE_DIFFUSIONDRIVE, import_checkpoint

    parser = argparse.ArgumentParser(prog="navsim-gmf import-checkpoint", description=import_checkpoint_main.__doc__)
    parser.add_argument("--from", dest="source", choices=IMPORT_SOURCES, required=True,
                        help="diffusiondrive: hustvl/DiffusionDrive's whole network (load it with "
                             "agent=gmf_drive_diffusiondrive); transfuser: NAVSIM's TransfuserAgent (backbone, "
                             "neck, agent and BEV heads; use it with agent.config.init_from)")
    parser.add_argument("src", type=Path, help="the checkpoint (.ckpt / .pth / .pt / .safetensors)")
    parser.add_argument("--out", type=Path, required=True, help="the converted .safetensors")
    parser.add_argument("--allow-unsafe-pickle", action="store_true",
                        help="read a checkpoint holding pickled Python objects (runs their code: trusted files only)")
    args = parser.parse_args(argv)
    count = import_checkpoint(args.src, args.out, args.source, allow_unsafe_pickle=args.allow_unsafe_pickle)
    print(f"wrote {count} tensors to {args.out}")
    if args.source == SOURCE_DIFFUSIONDRIVE:
        print(f"score with: run_pdm_score.py agent=gmf_drive_diffusiondrive agent.checkpoint_path={args.out.resolve()}")
    print(f"warm-start any variant with: agent.config.init_from={args.out.resolve()}")
    return EXIT_OK


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


def _resolve(name: str) -> Callable[[Sequence[str]], int]:
    module_name, function_name, _ = SUBCOMMANDS[name]
    return getattr(importlib.import_module(module_name), function_name)


def package_version() -> str:
    """The installed navsim-gmf version (the source tree's when not installed)."""
    try:
        from importlib.metadata import PackageNotFoundError, version

        return version(DISTRIBUTION_NAME)
    except PackageNotFoundError:
        from navsim_gmf import __version__

        return __version__


def _is_input_error(error: BaseException) -> bool:
    # Our domain errors share UserInputError; ValueError / OSError / KeyError are what the readers
    # and configs raise for a bad file, folder or value. Anything else is a bug: keep its traceback.
    from navsim_gmf.common.errors import UserInputError

    return isinstance(error, (UserInputError, ValueError, OSError, KeyError))


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of the ``navsim-gmf`` console script.

    An input error (a missing file, a bad value, an occupied output folder) prints one ``error:``
    line on stderr and exits with 2; ``--debug`` (or ``NAVSIM_GMF_DEBUG=1``) shows the traceback.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = bool(os.environ.get(DEBUG_ENV))
    while argv and argv[0] in (DEBUG_FLAG, VERSION_FLAG):
        if argv.pop(0) == VERSION_FLAG:
            print(f"navsim-gmf {package_version()}")
            return EXIT_OK
        debug = True
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in SUBCOMMANDS:
        lines = [f"usage: navsim-gmf [{DEBUG_FLAG}] [{VERSION_FLAG}] <command> [options]", "", "commands:"]
        lines += [f"  {name:<20} {help_text}" for name, (_, _, help_text) in SUBCOMMANDS.items()]
        lines += ["", f"{DEBUG_FLAG} (or {DEBUG_ENV}=1) shows the traceback of an error"]
        print("\n".join(lines))
        if argv and argv[0] not in ("-h", "--help"):
            print(f"\nunknown command {argv[0]!r}", file=sys.stderr)
            return EXIT_USAGE
        return EXIT_OK
    command = argv[0]
    try:
        return int(_resolve(command)(argv[1:]) or EXIT_OK)
    except KeyboardInterrupt:
        print(f"navsim-gmf {command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as error:  # noqa: BLE001 - sorted into input errors and bugs just below
        if debug or not _is_input_error(error):
            raise
        message = str(error.args[0]) if isinstance(error, KeyError) and error.args else str(error)
        print(f"navsim-gmf {command}: error: {message}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
