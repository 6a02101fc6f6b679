"""The ``train`` subcommand of `selfsup-depth` (hooked into `selfsup_depth.cli`).

``train`` resolves the settings in this order, later winning: the recipe's defaults, ``--preset``,
``--config FILE`` (JSON, or YAML with PyYAML), ``--set key=value`` and the explicit flags
(``--epochs``, ``--run-dir``, ...). Recipe settings are top-level keys; engine settings
(`TrainerConfig`) are the ``trainer`` section of a file or ``--set trainer.KEY=VALUE``. Everything
is checked, and the datasets and the networks are built, before anything is written (``--dry-run``
runs exactly that check and stops); the resolved settings are then written to ``RUN_DIR/config.json``,
which ``--config`` reads back to repeat a run.

``--resume auto`` (or ``--resume CHECKPOINT``) continues a run with every setting of its
``config.json``; only the steps, epochs, logging, workers and device (`RESUMABLE`) may be given
again with other values, and each such change is recorded in ``RUN_DIR/resumes.json``.
``config.json`` is never rewritten by a resume.

The recipe registry and the dataset factory are looked up when a command runs (``RECIPES`` and
``create_recipe`` from `selfsup_depth.recipes`, ``create_dataset`` from `selfsup_depth.data`, whose
names are those of the dataset registry `selfsup_depth.data.registry`), or injected by the caller
(tests, other front ends).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import signal
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from selfsup_depth._names import choose
from selfsup_depth.cli._common import (
    EXIT_FAILED,
    EXIT_OK,
    EXIT_USAGE,
    aspect_note,
    data_help,
    is_main_process,
    lookup_recipe,
    plain_help,
    positive_int,
    recipe_factories,
    say,
    setup_logging,
    stored_frame_size,
)
from selfsup_depth.cli._resume import (
    _RUN,
    _TRAINER,
    DATA_FILE_KEYS,
    RESUMABLE,
    _default_frame_stride,
    _new_run_section,
    _record_resume,
    _refuse_conflicts,
    _resume_hint,
    _resume_run,
    _run_section_conflicts,
    _train_flags,
    _training_camera,
    add_on_bad_frame_argument,
)

__all__ = ["RESUMABLE", "add_train_parser", "check_train_settings", "resolve_train_settings", "run_train"]

logger = logging.getLogger(__name__)

_METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
_SIZE_MULTIPLE = 32  # the ResNet networks halve the resolution five times
# -- settings -----------------------------------------------------------------------------------------


def resolve_train_settings(
    recipe_class: Any,
    *,
    defaults: Mapping[str, Any] | None = None,
    preset: str | None = None,
    config_file: str | os.PathLike | None = None,
    overrides: list[str] | None = None,
    flags: Mapping[str, Any] | None = None,
) -> tuple[Any, Any]:
    """The recipe config and the `TrainerConfig` of a run, from every source in order.

    Args:
        recipe_class: the recipe class (its ``config_class`` and optional ``presets`` mapping
            ``{preset_id: {key: value}}`` are used).
        defaults: dotted keys that replace the dataclass defaults (applied first).
        preset: a key of ``recipe_class.presets``.
        config_file: a JSON / YAML file: recipe keys at the top, engine keys under ``trainer``.
        overrides: ``key=value`` strings (``trainer.KEY`` for engine keys).
        flags: dotted keys set by explicit command-line flags (applied last).

    Returns:
        ``(recipe_config, trainer_config)``.

    Raises:
        ValueError: an unknown preset or key (with the valid ones), or a value of the wrong type.
    """
    from selfsup_depth.config import (
        build_config,
        check_keys,
        config_fields,
        flatten_keys,
        load_config_file,
        parse_overrides,
    )
    from selfsup_depth.engine import TrainerConfig

    config_class = recipe_class.config_class
    recipe_keys = config_fields(config_class)
    trainer_keys = config_fields(TrainerConfig, f"{_TRAINER}.")
    valid = {**recipe_keys, **trainer_keys}
    clash = {_RUN, _TRAINER} & set(recipe_keys)
    if clash:
        raise TypeError(f"{config_class.__name__}: the field names {sorted(clash)} are reserved by the CLI")
    sources: list[tuple[str, Mapping[str, Any]]] = [("defaults", defaults or {})]
    if preset is not None:
        presets = getattr(recipe_class, "presets", {}) or {}
        if not presets:
            raise ValueError(f"--preset: recipe {recipe_class.name!r} has no presets, got {preset!r}")
        sources.append((f"preset {preset!r}", choose(preset, presets, f"--preset (recipe {recipe_class.name!r})")))
    if config_file is not None:
        data = load_config_file(config_file)
        data.pop(_RUN, None)
        sources.append((str(config_file), data))
    if overrides:
        sources.append(("--set", parse_overrides(overrides)))
    if flags:
        sources.append(("command-line flags", {k: v for k, v in flags.items() if v is not None}))

    recipe_layers, trainer_layers, names = [], [], []
    for name, source in sources:
        flat = flatten_keys(source, valid)
        check_keys(flat, valid, source=name)
        recipe_layers.append({k: v for k, v in flat.items() if k in recipe_keys})
        trainer_layers.append({k[len(_TRAINER) + 1 :]: v for k, v in flat.items() if k in trainer_keys})
        names.append(name)
    recipe_config = build_config(config_class, *recipe_layers, names=names)
    trainer_config = build_config(TrainerConfig, *trainer_layers, names=names)
    return recipe_config, trainer_config


# -- the one validation ---------------------------------------------------------------------------------


def _multiples(value: int, multiple: int) -> str:
    low, high = value // multiple * multiple, (value // multiple + 1) * multiple
    return f"{low} or {high}" if low > 0 else str(high)


def check_train_settings(
    recipe_class: Any, recipe_config: Any, trainer_config: Any, *, origin: Callable[[str], str] | None = None
) -> None:
    """Check the settings of a run as the command line gave them; a `ValueError` in command-line words.

    Args:
        recipe_class: the recipe class (ResNet-based recipes, `DepthPoseRecipe`, need sizes that are
            multiples of 32).
        recipe_config: the resolved recipe config.
        trainer_config: the resolved `TrainerConfig` (its own checks ran when it was built).
        origin: ``origin(key)`` names where a key was set (``"--batch-size"``, ``"--set height"``);
            default ``"--set KEY"``.

    Raises:
        ValueError: a size, count or rate out of range, naming the option and a value that works.
    """
    from selfsup_depth.recipes.depth_pose import DepthPoseRecipe

    origin = origin or (lambda key: f"--set {key}")
    cfg = recipe_config
    for key in ("batch_size", "epochs", "scheduler_step_size", "height", "width"):
        value = getattr(cfg, key, None)
        if isinstance(value, int) and value < 1:
            raise ValueError(f"{origin(key)} {value}: expected a positive integer")
    if isinstance(recipe_class, type) and issubclass(recipe_class, DepthPoseRecipe):
        for key in ("height", "width"):
            value = getattr(cfg, key)
            if value % _SIZE_MULTIPLE:
                raise ValueError(
                    f"{origin(key)} {value}: the {recipe_class.name} networks need a {key} that is a "
                    f"multiple of {_SIZE_MULTIPLE}; use --set {key}={_multiples(value, _SIZE_MULTIPLE)}"
                )
    rate = getattr(cfg, "learning_rate", None)
    if isinstance(rate, float) and not rate > 0:
        raise ValueError(f"{origin('learning_rate')} {rate}: expected a positive learning rate")
    low, high = getattr(cfg, "min_depth", None), getattr(cfg, "max_depth", None)
    if isinstance(low, float) and isinstance(high, float) and not 0 < low < high:
        raise ValueError(
            f"{origin('min_depth')} {low}, {origin('max_depth')} {high}: expected 0 < min_depth < max_depth (mm)"
        )


def _origin(args: argparse.Namespace) -> Callable[[str], str]:
    """Where a setting was given on this command line, for messages."""
    flags = {"batch_size": "--batch-size", "epochs": "--epochs"}
    set_keys = {item.partition("=")[0].strip() for item in args.overrides}

    def origin(key: str) -> str:
        if key in flags and getattr(args, key) is not None:
            return flags[key]
        if key in set_keys:
            return f"--set {key}"
        return f"{key} (from {args.config})" if args.config else key

    return origin


# -- resume -------------------------------------------------------------------------------------------


def _resume_settings(
    recipe_class: Any, args: argparse.Namespace, run_dir: Path, stored: dict[str, Any]
) -> tuple[Any, Any, dict[str, list[Any]]]:
    """The run's stored settings with the allowed changes of this command line, and those changes."""
    from selfsup_depth.config import config_to_dict

    base = {k: v for k, v in stored.items() if k != _RUN}
    kept = resolve_train_settings(recipe_class, defaults=base)
    asked = resolve_train_settings(
        recipe_class,
        defaults=base,
        config_file=args.config,
        overrides=args.overrides,
        flags={**_train_flags(args), f"{_TRAINER}.run_dir": None},
    )

    def flat(pair: tuple[Any, Any]) -> dict[str, Any]:
        trainer = {f"{_TRAINER}.{k}": v for k, v in config_to_dict(pair[1]).items()}
        return {**config_to_dict(pair[0]), **trainer}

    before, after = flat(kept), flat(asked)
    changes = {k: [before[k], after[k]] for k in after if k != f"{_TRAINER}.run_dir" and after[k] != before.get(k)}
    conflicts = _run_section_conflicts(args, stored[_RUN])
    conflicts += [f"{k} {new} given, the run has {old}" for k, (old, new) in changes.items() if k not in RESUMABLE]
    _refuse_conflicts(conflicts, run_dir / "config.json")
    recipe_config, trainer_config = asked
    if "epochs" in changes:  # the recipe config stays the stored one; the engine's epochs take the change
        recipe_config = dataclasses.replace(recipe_config, epochs=kept[0].epochs)
        trainer_config = dataclasses.replace(trainer_config, epochs=changes["epochs"][1])
    trainer_config = dataclasses.replace(trainer_config, run_dir=str(run_dir))
    return recipe_config, trainer_config, changes


# -- train --------------------------------------------------------------------------------------------


def add_train_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``train`` to `subparsers`; the parsed namespace's ``func`` is :func:`run_train`."""
    from selfsup_depth.recipes import RECIPES

    parser = subparsers.add_parser(
        "train",
        help="train a recipe (Monodepth2, AF-SfMLearner, M-DASS)",
        description=plain_help(__doc__.split("\n\n")[1] + "\n\n" + __doc__.split("\n\n")[2]),
    )
    parser.add_argument("--recipe", help=f"{', '.join(RECIPES)} (required unless --resume)")
    parser.add_argument("--preset", help="a named set of settings of the recipe (e.g. an ablation ID)")
    parser.add_argument("--data", help=data_help("train"))
    parser.add_argument("--data-root", help="dataset folder (refused for synthetic data, which reads none)")
    parser.add_argument(
        "--cache-dir",
        metavar="C",
        help="read the training frames from this frame cache (selfsup-depth cache, same --data, "
        "--data-root and size); a stale cache is refused; a resume may name another copy of it",
    )
    parser.add_argument(
        "--intrinsics",
        metavar="K.txt|FX,FY,CX,CY|learn",
        help="--data frames: pixel K of the original frames: a file (a 3x3 K, or fx fy cx cy) or "
        "four comma-separated numbers; 'learn' (any data): the pose network predicts K (intrinsics=learn)",
    )
    parser.add_argument(
        "--mask",
        metavar="MASK.png|auto",
        help="--data frames: image of the valid image area (grey > 127), or 'auto' to detect the "
        "endoscope's field of view in the footage (as predict --mask auto); the rest is left out of "
        "the photometric and smoothness losses",
    )
    parser.add_argument(
        "--frame-stride",
        type=positive_int,
        metavar="N",
        help="--data frames or sfm_clip: a target's neighbours are N frames away (default: 1 for "
        f"frames, {_default_frame_stride('sfm_clip')} for sfm_clip, whose camera moves little between frames)",
    )
    parser.add_argument(
        "--pose-reading",
        choices=("as_stored", "inverted", "auto"),
        help="SCARED: how camera-pose is read where a split loads poses (training reads none; default: auto)",
    )
    parser.add_argument("--config", help="JSON or YAML settings file (recipe keys; engine keys under 'trainer')")
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="override a setting"
    )
    parser.add_argument("--run-dir", help="run folder (default: runs/RECIPE[-PRESET])")
    parser.add_argument("--epochs", type=positive_int, help="epochs (the recipe's 'epochs')")
    parser.add_argument("--batch-size", type=positive_int, help="batch size per process (the recipe's 'batch_size')")
    parser.add_argument("--max-steps", type=positive_int, help="stop after this many steps, with a checkpoint")
    parser.add_argument(
        "--resume",
        metavar="auto|CHECKPOINT",
        help="continue a run with the settings of its config.json: 'auto' for "
        "RUN_DIR/checkpoints/latest.pt (a fresh start when there is none), or a checkpoint",
    )
    parser.add_argument("--device", help="cpu, cuda or cuda:N (default: CUDA when available)")
    parser.add_argument("--seed", type=int, help="random seed")
    parser.add_argument("--num-workers", type=int, help="DataLoader workers per process")
    parser.add_argument("--val-split", help="validation split (default: val)")
    parser.add_argument("--no-val", action="store_true", help="no validation at epoch ends")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--tensorboard", action="store_true", help="also log to TensorBoard (needs tensorboard)")
    parser.add_argument(
        "--encoder-weights",
        metavar="imagenet|none|FILE",
        help="the ResNet encoders' initialisation, the recipe's 'encoder_weights' (default imagenet: "
        "torchvision's file from torch's cache, never downloaded; none: random, on purpose)",
    )
    parser.add_argument(
        "--vgg-weights",
        metavar="imagenet|none|FILE",
        help="M-DASS' VGG, the recipe's 'vgg_weights' (default imagenet; none: random features)",
    )
    parser.add_argument("--init-from", metavar="FILE", help="fine-tune from a model of convert / export / train")
    add_on_bad_frame_argument(parser)
    parser.add_argument(
        "--dry-run",
        action="store_true",
        help="run the checks a real run starts with (settings, data, networks), write nothing",
    )
    parser.set_defaults(func=run_train)
    return parser


def run_train(
    args: argparse.Namespace,
    *,
    recipes: Mapping[str, Any] | None = None,
    create_recipe: Callable[..., Any] | None = None,
    create_dataset: Callable[..., Any] | None = None,
) -> int:
    """Run ``selfsup-depth train``; returns the exit status.

    Args:
        args: the parsed arguments of :func:`add_train_parser`.
        recipes: ``{name: recipe class}`` (default ``selfsup_depth.recipes.RECIPES``).
        create_recipe: ``create_recipe(name, config) -> Recipe`` (default ``selfsup_depth.recipes.create_recipe``).
        create_dataset: ``create_dataset(name, *, root, split, config) -> Dataset``
            (default ``selfsup_depth.data.create_dataset``: the registry's datasets with a ``train`` builder).

    Returns:
        0 when training completed or reached ``--max-steps``; 128 + the signal number when SIGTERM /
        Ctrl-C stopped it (a checkpoint was saved); 1 when it failed (non-finite loss with
        ``on_nan=stop``, a diverged loss); 2 for a bad setting, recipe, preset, file or dataset
        (nothing written), or a damaged frame (``--on-bad-frame error``).

    Raises:
        selfsup_depth.engine.run_lock.RunLockedError: another process writes the run folder (nothing
            written); ``selfsup-depth`` reports it with status 2.
        selfsup_depth.atomic.DiskFullError: the disk filled (nothing lost); reported with status 1.
    """
    setup_logging()
    try:
        recipes, create_recipe = recipe_factories(recipes, create_recipe)
        resumed = _resume_run(args)
        if resumed is None and args.recipe is None:
            raise ValueError("--recipe: required for a new run (one of " + ", ".join(recipes) + ")")
        run = dict(resumed[1][_RUN]) if resumed else _new_run_section(args)
        recipe_class = lookup_recipe(recipes, run["recipe"])
        changes: dict[str, list[Any]] = {}
        if resumed:
            recipe_config, trainer_config, changes = _resume_settings(recipe_class, args, *resumed)
        else:
            default_run_dir = Path("runs") / (args.recipe + (f"-{args.preset}" if args.preset else ""))
            recipe_config, trainer_config = resolve_train_settings(
                recipe_class,
                defaults={f"{_TRAINER}.run_dir": str(default_run_dir)},
                preset=args.preset,
                config_file=args.config,
                overrides=args.overrides,
                flags=_train_flags(args),
            )
        check_train_settings(recipe_class, recipe_config, trainer_config, origin=_origin(args))
        from selfsup_depth.engine.run_lock import ensure_unlocked

        if os.environ.get("RANK", "0") == "0":  # torchrun's other ranks: rank 0 holds the folder's lock
            ensure_unlocked(trainer_config.run_dir)  # a folder another process writes: refused before any work
        if create_dataset is None:
            from selfsup_depth.data import create_dataset as default_create_dataset
            from selfsup_depth.data.registry import get_dataset_spec

            build_dataset: Callable[..., Any] = default_create_dataset

            spec = get_dataset_spec(run["data"], kind="train", what="--data")
            if run["data_root"] is not None and not spec.reads_root:
                given = args.data_root or run["data_root"]
                raise ValueError(
                    f"--data-root {given}: the {spec.name!r} data is generated and reads no folder; "
                    "leave --data-root out"
                )
        else:
            build_dataset = create_dataset
        from selfsup_depth.config import config_to_dict, write_config_json
        from selfsup_depth.engine import Trainer, run_lock, seed_everything
        from selfsup_depth.evaluation import evaluate_depth

        seed_everything(trainer_config.seed)  # before data and networks: reproducible synthetic data and weights
        reading = getattr(args, "pose_reading", None)
        data_options = {"options": {"pose_reading": reading}} if reading else {}
        frames_options = {k: run[k] for k in DATA_FILE_KEYS if run.get(k) is not None}
        if frames_options:
            data_options = {"options": {**data_options.get("options", {}), **frames_options}}
        train_options: dict[str, Any] = dict(data_options)
        if create_dataset is None:  # uint8 samples: the engine builds the pyramids on its device
            train_options["output"] = "auto"
        # a resume may name another copy of the cache (it cannot change the samples: a stale one is refused)
        cache_dir = getattr(args, "cache_dir", None) or run.get("cache_dir")
        if cache_dir is not None:
            train_options["cache_dir"] = cache_dir
        train_data = build_dataset(
            run["data"], root=run["data_root"], split="train", config=recipe_config, **train_options
        )
        val_data = None
        if run["val_split"] is not None:
            val_data = build_dataset(
                run["data"], root=run["data_root"], split=run["val_split"], config=recipe_config, **data_options
            )
        camera = _training_camera(train_data) if create_dataset is None else {}  # an injected one: no extra read
        note = aspect_note(stored_frame_size(train_data), (recipe_config.height, recipe_config.width), "train")
        batch = trainer_config.batch_size or recipe_config.batch_size
        if trainer_config.drop_last and len(train_data) < batch:
            raise ValueError(
                f"{_origin(args)('batch_size')} {batch}: the training split has {len(train_data)} "
                "samples, fewer than one batch (use a smaller batch size)"
            )
        from contextlib import nullcontext

        from selfsup_depth.networks.weights import collect_missing_weights
        from selfsup_depth.recipes import weights_from_checkpoint

        # a resume's weights come from its checkpoint; every missing weights file is named in one message
        with weights_from_checkpoint() if resumed else nullcontext(), collect_missing_weights():
            recipe = create_recipe(run["recipe"], recipe_config)
        if getattr(args, "init_from", None):  # fine-tuning: the networks the file holds start from it
            from selfsup_depth.convert import init_from_command_line

            say(init_from_command_line(recipe, args.init_from, resumed=bool(resumed)))
        run_dir = Path(trainer_config.run_dir)
        if note:
            say(note)
        if args.dry_run:
            action = f"resume of {run_dir}" if resumed else f"new run in {run_dir}"
            say(f"settings, data and networks checked for a {action} (dry run: nothing written)")
            return EXIT_OK
        from tqdm.contrib.logging import logging_redirect_tqdm

        lock = run_lock(run_dir, "train") if is_main_process() else nullcontext()  # one writer per run folder
        with lock, logging_redirect_tqdm():  # log lines above the progress bar, not through it
            if is_main_process():
                if resumed:
                    _record_resume(run_dir, str(args.resume), changes)
                else:
                    settings = {_RUN: run, **config_to_dict(recipe_config), _TRAINER: trainer_config}
                    write_config_json(settings, run_dir / "config.json")
            trainer = Trainer(
                recipe,
                train_data,
                trainer_config,
                val_dataset=val_data,
                validate=evaluate_depth if val_data is not None else None,
                data_info={"name": run["data"], **camera},
            )
            result = trainer.fit(resume=args.resume)
    except (ValueError, TypeError, FileNotFoundError, ImportError) as err:
        say(f"selfsup-depth train: error: {err}", error=True)
        return EXIT_USAGE
    except RuntimeError as err:
        say(f"selfsup-depth train: failed: {err}", error=True)
        return EXIT_FAILED
    where = f"checkpoint {result.checkpoint}" if result.checkpoint else "no checkpoint"
    if result.interrupted:
        say(
            f"stopped by {result.stop_reason} at step {result.global_step}; {where}; resume with: "
            f"{_resume_hint(result.run_dir)}"
        )
        return 128 + int(signal.Signals[result.stop_reason])
    summary = f"{result.stop_reason}: {result.global_step} steps, {result.epochs} epochs; {where}"
    if result.val_metrics:
        summary += "; val " + ", ".join(f"{k} {result.val_metrics[k]:.4f}" for k in _METRICS if k in result.val_metrics)
    say(summary)
    if result.stop_reason == "max_steps" and result.total_steps and result.total_steps > result.global_step:
        say(f"to train the remaining epochs: {_resume_hint(result.run_dir, '--max-steps', str(result.total_steps))}")
    return EXIT_OK
