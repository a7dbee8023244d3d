"""The package's public API: every exported name resolves, and importing the package loads no torch."""

import subprocess
import sys

import poserefine


def test_every_export_resolves_to_the_named_object():
    for name in poserefine.__all__:
        obj = getattr(poserefine, name)
        assert getattr(obj, "__name__", name) == name, name


def test_import_is_cheap():
    code = "import sys, poserefine; print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"
