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


LAZY_PACKAGES = ("poserefine", "poserefine.geometry", "poserefine.losses", "poserefine.refine", "poserefine.render")


def test_every_package_export_resolves_to_its_object_whatever_was_imported_before():
    """A package's lazy names are never shadowed by a submodule of the same name (importing the submodule would set
    the package's attribute to the module), and each resolves to what its module defines."""
    import importlib
    import pkgutil
    import types

    for pkg_name in LAZY_PACKAGES:
        pkg = importlib.import_module(pkg_name)
        submodules = {m.name for m in pkgutil.iter_modules(pkg.__path__)}
        assert not set(pkg._EXPORTS) & submodules, pkg_name
        for name, module in pkg._EXPORTS.items():
            importlib.import_module(f"{pkg_name}.{module}")  # the defining module first, as other code may
            obj = getattr(pkg, name)
            assert not isinstance(obj, types.ModuleType) and obj is getattr(sys.modules[f"{pkg_name}.{module}"], name)
        assert set(pkg.__all__) <= set(pkg._EXPORTS) and set(pkg._EXPORTS) <= set(dir(pkg)), pkg_name


def test_the_settings_and_their_packages_load_without_torch():
    """What the CLI builds its options from, and checks before loading anything, imports no torch."""
    code = ("import sys\n"
            "from poserefine.refine.config import RefineConfig\n"
            "from poserefine.losses import LOSS_TERMS, LossWeights, OBJECTIVES\n"
            "from poserefine.device import resolve_device\n"
            "RefineConfig(weights=LossWeights(perceptual=0.0)).fingerprint(); resolve_device('cpu')\n"
            "print(sorted(m for m in ('torch', 'numpy', 'cv2', 'trimesh') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]", out
