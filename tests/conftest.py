"""Shared fixtures: the bundled real sample (samples/), never ../shared."""

from __future__ import annotations

import importlib
import json
import shutil
import sys
from contextlib import contextmanager
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO / "samples"
YCBV = SAMPLES / "ycbv-real"
LMO = SAMPLES / "lmo-unlabeled"
FOAM_BRICK = 21


@pytest.fixture(scope="session")
def ycbv_root() -> Path:
    return YCBV


@pytest.fixture(scope="session")
def ycbv():
    from poserefine.io.bop import BopDataset

    return BopDataset(YCBV, symmetric_obj_ids=(14, 21))


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread():
    """One torch thread: these small ops gain little from a second one, and two spinning OpenMP threads on a busy
    2-core machine are 30x slower (measured in benchmarks/render.py's notes)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


_LOCAL_HOSTS = {"localhost", "::1", "0.0.0.0", ""}


def _is_local(host: object) -> bool:
    """Whether ``host`` (an address's first element, or getaddrinfo's host) names this machine."""
    if host is None:
        return True
    if isinstance(host, bytes):
        host = host.decode(errors="replace")
    return isinstance(host, str) and (host in _LOCAL_HOSTS or host.startswith("127."))


@pytest.fixture(autouse=True)
def no_network(monkeypatch):
    """No test may touch the network: a name lookup of, or an IP connection to, any host but this machine raises in
    the test and fails it, also where the code catches the error (the weights loaders fall back to a warning).
    Unix sockets and loopback (multiprocessing, torch.distributed's local rendezvous) stay open. Each test starts
    with an empty failed-download cache, so that every test that would download is caught, not only the first.
    Subprocesses are not covered."""
    import socket

    from poserefine.io import weights

    attempts: list[str] = []
    connect, connect_ex, getaddrinfo = socket.socket.connect, socket.socket.connect_ex, socket.getaddrinfo

    def refuse(what: str) -> OSError:
        attempts.append(what)
        return OSError(f"network access blocked in tests ({what})")

    def guarded(real):
        def call(self, address, *args):
            if self.family in (socket.AF_INET, socket.AF_INET6) and not _is_local(address[0]):
                raise refuse(f"connect to {address!r}")
            return real(self, address, *args)
        return call

    def guarded_getaddrinfo(host, *args, **kw):
        if not _is_local(host):
            attempts.append(f"name lookup of {host!r}")
            raise socket.gaierror(socket.EAI_NONAME, f"network access blocked in tests (name lookup of {host!r})")
        return getaddrinfo(host, *args, **kw)

    monkeypatch.setattr(socket.socket, "connect", guarded(connect))
    monkeypatch.setattr(socket.socket, "connect_ex", guarded(connect_ex))
    monkeypatch.setattr(socket, "getaddrinfo", guarded_getaddrinfo)
    monkeypatch.setattr(weights, "_FAILED_DOWNLOADS", {})
    yield
    if attempts:
        pytest.fail(f"the test touched the network: {'; '.join(attempts)}", pytrace=False)


@pytest.fixture
def hub_offline(monkeypatch):
    """No pretrained weights, as on a machine without internet, torch hub's cache or a weights file in the
    environment: torch hub's download fails without reaching the network, and the weights loaders take their
    offline path (a warning, the part off)."""
    from urllib.error import URLError

    import torch

    monkeypatch.delenv("POSEREFINE_ALEXNET", raising=False)
    monkeypatch.delenv("POSEREFINE_RESNET_WEIGHTS", raising=False)

    def offline(url: str, *args, **kw):
        raise URLError(f"offline (tests): {url}")

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", offline)


def make_folder(tmp_path: Path, with_camera: bool = True, with_models: bool = True, name: str = "frame_000007") -> Path:
    """A plain folder of frames (``rgb/NAME.png``, ``depth/NAME.png``, optionally ``camera.json`` and ``models/``) made
    from the sample's RGB-D frame."""
    src = YCBV / "test" / "000001"
    root = tmp_path / "frames"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    shutil.copy(src / "rgb" / "000001.png", root / "rgb" / f"{name}.png")
    shutil.copy(src / "depth" / "000001.png", root / "depth" / f"{name}.png")
    if with_camera:
        cam = json.loads((src / "scene_camera.json").read_text())["1"]
        (root / "camera.json").write_text(json.dumps({"cam_K": cam["cam_K"], "depth_scale": cam["depth_scale"]}))
    if with_models:
        (root / "models").mkdir()
        shutil.copy(YCBV / "models" / f"obj_{FOAM_BRICK:06d}.ply", root / "models")
    return root


@contextmanager
def benchmark_module(name: str):
    """A module of ``benchmarks/`` (they import each other by name, so the folder is on the path while it is used)."""
    sys.path.insert(0, str(REPO / "benchmarks"))
    try:
        yield importlib.import_module(name)
    finally:
        sys.path.remove(str(REPO / "benchmarks"))
