"""The ``poserefine`` command group. Each command lives in its own module and only parses arguments.

The group imports a command's module only when that command runs (or shows its help): the commands pull in torch and
most of the library, and ``poserefine --help`` or a mistyped command should answer at once. Its command list is
:data:`COMMANDS`; ``tests/cli/test_entry_points.py`` checks it against the commands themselves.
"""

from __future__ import annotations

import atexit
import importlib
import os
import sys
from collections.abc import Iterator, Mapping

import click

COMMANDS: dict[str, tuple[str, str]] = {
    # name -> (module of this package, the click command in it)
    "batch": ("batch_cmd", "batch_cmd"),
    "demo": ("demo_cmd", "demo_cmd"),
    "eval": ("eval_cmd", "eval_cmd"),
    "finetune": ("finetune_cmd", "finetune_cmd"),
    "merge": ("batch_cmd", "merge_cmd"),
    "predict": ("predict_cmd", "predict_cmd"),
    "refine": ("refine_cmd", "refine_cmd"),
    "render": ("render_cmd", "render_cmd"),
    "study": ("study_cmd", "study_cmd"),
    "synth": ("synth_cmd", "synth_cmd"),
    "train": ("train_cmd", "train_cmd"),
}

SUMMARIES: dict[str, str] = {
    # name -> the first paragraph of the command's help, for the group's command list without importing it
    "batch": 'Refine every initial estimate in DATASET (a BOP root or a plain folder, see docs/formats.md) '
             'and write OUT/results.csv.',
    "demo": 'Refine the foam brick (obj 21) of the bundled YCB-Video frame from its ground truth perturbed by'
            " 15 deg and 2 cm (seed 0), with the frame's visible mask as M^P, and compare initial and refined"
            ' poses with the ground truth.',
    "eval": 'Evaluate RESULTS (a BOP results CSV) against the ground truth of DATASET (a BOP root).',
    "finetune": 'Fine-tune the network of --model on the unlabeled RGB-D frames of DATASET/SPLIT (Self6D '
                'stage 2).',
    "merge": 'Combine shard outputs (batch output folders or results CSVs) into one BOP results CSV.',
    "predict": 'Detect objects and estimate their poses and visible masks in every image of '
               'DATASET_ROOT/SPLIT.',
    "refine": 'Refine the pose of MODEL in one frame by minimising L_self, starting from --init (or the '
              'network of --init-model).',
    "render": 'Render a pose of MODEL with K and draw it: rendered colours blended over the image, the '
              'silhouette contour and the projected 3D bounding box (pose green, --init red, --gt blue).',
    "study": 'Optimise L_self on each of N instances of DATASETS (BOP roots with ground truth) and record, '
             'per iteration, the mean and spread of L_self, each term, rotation / translation error and '
             'ADD(-S) recall.',
    "synth": 'Render N training images of the given objects into OUT/SPLIT in BOP train format (rgb, depth, '
             'mask, mask_visib, scene_gt, scene_gt_info, scene_camera) and OUT/models. Same arguments, same '
             'bytes; a rerun resumes.',
    "train": 'Train the pose network on DATASET_ROOT/SPLIT (a BOP folder with scene_gt, scene_gt_info and '
             'mask_visib).',
}


def _load(name: str) -> click.Command:
    module, attribute = COMMANDS[name]
    return getattr(importlib.import_module(f"{__package__}.{module}"), attribute)


class _LazyCommands(Mapping):
    """``group.commands`` for code that reads it (the CLI reference, tests): each command imported when read."""

    def __getitem__(self, name: str) -> click.Command:
        if name not in COMMANDS:
            raise KeyError(name)
        return _load(name)

    def __iter__(self) -> Iterator[str]:
        return iter(sorted(COMMANDS))

    def __len__(self) -> int:
        return len(COMMANDS)


class LazyGroup(click.Group):
    """A click group whose commands are imported when first used (:data:`COMMANDS`)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.commands = _LazyCommands()

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        return _load(name) if name in COMMANDS else None

    def invoke(self, ctx: click.Context):
        """Run the command; Ctrl-C before the command took over (while its module loads) exits with 130 too, as
        ``handle_errors`` makes it do while the command runs (click would say ``Aborted!`` and exit with 1)."""
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt:
            click.echo("interrupted", err=True)
            ctx.exit(130)

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        """The command list of ``--help``, from :data:`SUMMARIES` (as click would shorten each command's help)."""
        names = self.list_commands(ctx)
        limit = formatter.width - 6 - max(len(name) for name in names)
        # a stand-in command with the summary as its help shortens it as the real one would be
        rows = [(name, click.Command(name, help=SUMMARIES[name]).get_short_help_str(limit)) for name in names]
        with formatter.section("Commands"):
            formatter.write_dl(rows)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 110})
@click.version_option(package_name="poserefine")
def cli() -> None:
    """Refine 6D object poses in RGB-D frames by differentiable rendering (Self6D), on a plain CPU.

    Poses are model-to-camera in the OpenCV camera; files use BOP units (mm), the library uses metres.
    """


def main() -> None:
    """The console script (and ``python -m``): run :func:`cli`, then end the process without the interpreter's
    teardown. Once a command has returned, what is left to do is the ``atexit`` handlers (run here: worker pools,
    temporary folders, logging) and freeing every module's objects one by one, which with torch, numba and Open3D
    loaded takes a large part of a short call; the operating system frees them at once."""
    try:
        cli.main(prog_name="poserefine")  # standalone: ends in SystemExit with the command's exit code
        code = 0
    except SystemExit as exc:
        code = exc.code
    if code is not None and not isinstance(code, int):
        print(code, file=sys.stderr)  # sys.exit("message"), as the interpreter would print it
        code = 1
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (| head): nothing more can be said
            pass
    os._exit(code or 0)


if __name__ == "__main__":  # python -m poserefine.cli.main, and torchrun -m poserefine.cli.main
    main()
