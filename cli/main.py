"""The ``poserefine`` command group. Each command lives in its own module and only parses arguments."""

from __future__ import annotations

import click

from .batch_cmd import batch_cmd, merge_cmd
from .demo_cmd import demo_cmd
from .eval_cmd import eval_cmd
from .finetune_cmd import finetune_cmd
from .predict_cmd import predict_cmd
from .refine_cmd import refine_cmd
from .render_cmd import render_cmd
from .study_cmd import study_cmd
from .train_cmd import train_cmd
from .synth_cmd import synth_cmd


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 110})
@click.version_option(package_name="poserefine")
def cli() -> None:
    """Refine 6D object poses in RGB-D frames by differentiable rendering (Self6D), on a plain CPU.

    Poses are model-to-camera in the OpenCV camera; files use BOP units (mm), the library uses metres.
    """


for command in (batch_cmd, demo_cmd, eval_cmd, finetune_cmd, merge_cmd, predict_cmd, refine_cmd, render_cmd, study_cmd, synth_cmd, train_cmd):
    cli.add_command(command)


if __name__ == "__main__":  # python -m poserefine.cli.main, and torchrun -m poserefine.cli.main
    cli()
