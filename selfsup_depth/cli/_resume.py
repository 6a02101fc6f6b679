"""The ``run`` section of ``train``'s config.json: what a new run stores, and how ``--resume`` reads it back
(the stored settings, the refused conflicts, the allowed changes); the command-line flags that set
engine keys, and the commands ``train`` prints to continue a run."""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import os
import shlex
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from selfsup_depth import __version__

logger = logging.getLogger(__name__)

_TRAINER = "trainer"
_RUN = "run"  # metadata section of config.json, ignored when the file is read back

RESUMABLE = frozenset(
    {
        "epochs",
        "trainer.epochs",
        "trainer.max_steps",
        "trainer.log_every",
        "trainer.progress",
        "trainer.tensorboard",
        "trainer.num_workers",
        "trainer.device",
        "trainer.checkpoint_every",
        "trainer.keep_step_checkpoints",
        "trainer.dist_timeout_minutes",
        "trainer.max_nonfinite_steps",
    }
)
"""The settings a resume may change (recorded in ``resumes.json``); any other difference is refused."""


_FRAME_STRIDE_DATA = ("frames", "sfm_clip")  # the --data that read --frame-stride
_FRAMES_ONLY = ("intrinsics", "mask")
LEARN = "learn"
"""``--intrinsics learn``: no K is known; the pose network learns it (the recipe's ``intrinsics="learn"``)."""
DATA_FILE_KEYS = (*_FRAMES_ONLY, "frame_stride", "on_bad_frame")
"""The ``run`` keys handed to the dataset builder as data options (``--intrinsics``, ``--mask``,
``--frame-stride``, ``--on-bad-frame``)."""


def add_on_bad_frame_argument(parser: argparse.ArgumentParser) -> None:
    """``--on-bad-frame error|skip`` (stored in the ``run`` section; a resume may give another choice)."""
    from selfsup_depth.data.bad_frames import BAD_FRAME_CHOICES

    parser.add_argument(
        "--on-bad-frame",
        choices=BAD_FRAME_CHOICES,
        help="a damaged frame (a truncated or corrupt file, a frame of another size, an undecodable video "
        "frame, a truncated video): 'error' (default) stops with its name, before training where the "
        "damage can be seen then; 'skip' leaves it out with the samples that need it, and counts and "
        "reports it at the end (a resume may change the choice)",
    )


def _train_flags(args: argparse.Namespace) -> dict[str, Any]:
    """The settings ``train``'s explicit flags give (None: not given)."""
    return {
        "epochs": args.epochs,
        "batch_size": args.batch_size,
        "trainer.run_dir": args.run_dir,
        "trainer.max_steps": args.max_steps,
        "trainer.device": args.device,
        "trainer.seed": args.seed,
        "trainer.num_workers": args.num_workers,
        "trainer.progress": False if args.no_progress else None,
        "trainer.tensorboard": True if args.tensorboard else None,
        "encoder_weights": args.encoder_weights,
        "vgg_weights": args.vgg_weights,
        # --intrinsics learn: the recipe's intrinsics setting (the pose network predicts K)
        "intrinsics": "learn" if getattr(args, "intrinsics", None) == LEARN else None,
    }


def _resume_hint(run_dir: Path | str, *extra: str) -> str:
    return shlex.join(["selfsup-depth", "train", "--run-dir", str(run_dir), "--resume", "auto", *extra])


def _default_frame_stride(data: str) -> int:
    """The frame stride a new run of `data` stores when ``--frame-stride`` is not given."""
    from selfsup_depth.data.sfm_clip_training import SFM_CLIP_FRAME_STRIDE

    return SFM_CLIP_FRAME_STRIDE if data == "sfm_clip" else 1


def _new_run_section(args: argparse.Namespace) -> dict[str, Any]:
    """The ``run`` section of a new run's config.json: what a resume reads back, paths absolute."""
    data = args.data or "synthetic"
    given = {k: getattr(args, k, None) for k in DATA_FILE_KEYS}
    if given["intrinsics"] == LEARN and data != "frames":
        given["intrinsics"] = None  # the recipe learns K; data with its own K keeps it for the loader
    frames_only = [k for k in _FRAMES_ONLY if given[k] is not None]
    if frames_only and data != "frames":
        raise ValueError(f"--{', --'.join(frames_only)}: only --data frames reads them, not {data!r}")
    if given["frame_stride"] is not None and data not in _FRAME_STRIDE_DATA:
        raise ValueError(
            f"--frame-stride: only --data {' and '.join(_FRAME_STRIDE_DATA)} read it, not {data!r} "
            "(their samples take the neighbours of the split files)"
        )
    run: dict[str, Any] = {
        "recipe": args.recipe,
        "preset": args.preset,
        "data": data,
        "data_root": stored_path(args.data_root),
        "val_split": None if args.no_val else (args.val_split or "val"),
        "library_version": __version__,
        **{k: stored_path(given[k]) for k in frames_only},
    }
    if data in _FRAME_STRIDE_DATA:
        run["frame_stride"] = given["frame_stride"] or _default_frame_stride(data)
    if given["on_bad_frame"] is not None:  # absent: "error", the datasets' default
        run["on_bad_frame"] = given["on_bad_frame"]
    if getattr(args, "cache_dir", None):
        run["cache_dir"] = str(Path(args.cache_dir).resolve())
    return run


def _training_camera(dataset: Any) -> dict[str, Any]:
    """``{"K_normalized": 3x3 list}`` of the training frames (from the first sample), or {} when the
    samples carry no ``K_norm`` or no known K (``--intrinsics learn``: a placeholder); checkpoints
    record it for ``predict --dataset-intrinsics``."""
    if getattr(dataset, "learn_intrinsics", False):
        return {}
    sample = dataset[0] if len(dataset) else None
    K_norm = sample.get("K_norm") if isinstance(sample, Mapping) else None
    return {} if K_norm is None else {"K_normalized": [[float(v) for v in row] for row in K_norm.tolist()]}


# -- resume -------------------------------------------------------------------------------------------


def _resume_run(args: argparse.Namespace) -> tuple[Path, dict[str, Any]] | None:
    """``(run folder, its config.json)`` of the run ``--resume`` continues; None for a fresh start."""
    from selfsup_depth.config import load_config_file

    if args.resume is None:
        return None
    if args.resume == "auto":
        if args.run_dir is None and args.recipe is None:
            raise ValueError("--resume auto: give the run folder with --run-dir (the one holding config.json)")
        run_dir = Path(args.run_dir or Path("runs") / (args.recipe + (f"-{args.preset}" if args.preset else "")))
        if not (run_dir / "config.json").is_file() and not (run_dir / "checkpoints" / "latest.pt").is_file():
            return None  # nothing to resume: a fresh start, as --resume auto promises
    else:
        checkpoint = Path(args.resume)
        if not checkpoint.is_file():
            raise FileNotFoundError(f"--resume: checkpoint {str(checkpoint)!r} does not exist")
        default = checkpoint.parent.parent if checkpoint.parent.name == "checkpoints" else checkpoint.parent
        run_dir = Path(args.run_dir) if args.run_dir else default
    config_path = run_dir / "config.json"
    if not config_path.is_file():
        raise FileNotFoundError(
            f"--resume: {str(config_path)!r} does not exist; a resume takes every setting from "
            "the run's config.json (give the run folder with --run-dir)"
        )
    stored = load_config_file(config_path)
    if not isinstance(stored.get(_RUN), dict) or "recipe" not in stored[_RUN]:
        raise ValueError(
            f"--resume: {str(config_path)!r} has no '{_RUN}' section naming the recipe; "
            "it was not written by 'selfsup-depth train'"
        )
    if getattr(args, "on_bad_frame", None):  # a choice of this command, not of the run
        stored[_RUN]["on_bad_frame"] = args.on_bad_frame
    return run_dir, stored


def _refuse_conflicts(conflicts: list[str], config_path: Path) -> None:
    if conflicts:
        raise ValueError(
            f"--resume: {'; '.join(conflicts)} -- a resume keeps the settings of {str(config_path)!r}; "
            f"only {', '.join(sorted(k.removeprefix('trainer.') for k in RESUMABLE))} may change "
            "(start a new run in another --run-dir to change the others)"
        )


def stored_path(text: str | None) -> str | None:
    """How the ``run`` section stores a path flag: an existing file or folder as an absolute path
    (a resume from another folder finds it), anything else (``auto``, ``FX,FY,CX,CY``, a path
    that does not exist, which the data check then refuses) as given."""
    if text is None:
        return None
    return os.path.abspath(text) if os.path.exists(text) else text


def _run_section_conflicts(args: argparse.Namespace, run: Mapping[str, Any]) -> list[str]:
    """The recipe, preset, data, data-file and validation flags that differ from the run's ``run`` section.

    A flag that is not given again takes the stored value (the stored data root, K and mask);
    a path given again is the same when it names the same file as the stored one.
    """
    conflicts = []
    given = (
        ("--recipe", args.recipe, run.get("recipe")),
        ("--preset", args.preset, run.get("preset")),
        ("--data", args.data, run.get("data")),
        ("--data-root", args.data_root, run.get("data_root")),
        ("--intrinsics", getattr(args, "intrinsics", None), run.get("intrinsics")),
        ("--mask", getattr(args, "mask", None), run.get("mask")),
        ("--frame-stride", getattr(args, "frame_stride", None), run.get("frame_stride")),
    )
    for flag, new, old in given:
        if new is None:
            continue
        same = new == old
        if not same and isinstance(new, str) and isinstance(old, str):
            same = stored_path(new) == old or os.path.abspath(new) == os.path.abspath(old)
        if not same:
            conflicts.append(f"{flag} {new} given, the run has {old}")
    if args.no_val or args.val_split is not None:
        new = None if args.no_val else args.val_split
        if new != run.get("val_split"):
            conflicts.append(
                f"{'--no-val' if args.no_val else f'--val-split {new}'} given, the run validates on "
                f"{run.get('val_split')}"
            )
    return conflicts


def _record_resume(run_dir: Path, checkpoint: str, changes: Mapping[str, list[Any]]) -> Path:
    """Append this resume and its setting changes to ``RUN_DIR/resumes.json`` (config.json stays as written)."""
    from selfsup_depth.atomic import atomic_write_text

    path = run_dir / "resumes.json"
    records: list[Any] = []
    if path.is_file():
        try:
            records = json.loads(path.read_text(encoding="utf-8")).get("resumes", [])
        except (json.JSONDecodeError, AttributeError):
            logger.warning("%s is not a resume record; starting a new one", path)
    records.append(
        {
            "time": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "resume": checkpoint,
            "library_version": __version__,
            "changed": {k: {"was": old, "now": new} for k, (old, new) in changes.items()},
        }
    )
    text = json.dumps({"resumes": records}, indent=2) + "\n"
    return atomic_write_text(path, text)
