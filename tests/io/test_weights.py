"""load_weights: a user's file or $ENV file is loaded and handed over; anything missing gives None and one warning."""

import warnings

import pytest
import torch

from poserefine.io.weights import WeightsMissingWarning, load_weights

URL = "https://example.invalid/models/net-0000.pth"


def _load(path=None, **kw):
    args = dict(what="Net", consequence="net off", parameter="net_weights")
    return load_weights(lambda state: state["w"] * 2, URL, path, "POSEREFINE_TEST_WEIGHTS", False, **(args | kw))


def test_a_file_or_the_environment_variable_is_loaded(tmp_path, monkeypatch):
    torch.save({"w": torch.tensor([1.5])}, tmp_path / "a.pth")
    torch.save({"w": torch.tensor([4.0])}, tmp_path / "b.pth")
    monkeypatch.setenv("POSEREFINE_TEST_WEIGHTS", str(tmp_path / "b.pth"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _load(tmp_path / "a.pth").item() == 3.0  # the given file wins over the variable
        assert _load().item() == 8.0


def test_missing_unfit_or_unavailable_weights_warn_once_and_give_none(tmp_path, monkeypatch):
    monkeypatch.delenv("POSEREFINE_TEST_WEIGHTS", raising=False)
    with pytest.warns(WeightsMissingWarning, match=r"net off: .*no Net weights file given.*net_weights or "
                                                   r"\$POSEREFINE_TEST_WEIGHTS \(torchvision's net-0000.pth\)") as rec:
        assert _load() is None
    assert len(rec) == 1
    torch.save({"other": torch.zeros(1)}, tmp_path / "c.pth")
    with pytest.warns(WeightsMissingWarning, match="KeyError"):
        assert _load(tmp_path / "c.pth") is None  # `use` raised: the weights do not fit
    with pytest.warns(WeightsMissingWarning, match="tiny nets have none"):
        assert _load(tmp_path / "c.pth", unavailable="tiny nets have none") is None


def test_a_failed_download_is_tried_once_per_process_within_a_timeout(monkeypatch):
    """Offline, each load still warns and gives None, but only the first one asks the network, with a socket timeout
    in force during the attempt and the process's own restored after it."""
    import socket
    from urllib.error import URLError

    from poserefine.io import weights

    monkeypatch.delenv("POSEREFINE_TEST_WEIGHTS", raising=False)
    monkeypatch.setattr(weights, "_FAILED_DOWNLOADS", {})
    calls = []

    def offline(url, **kw):
        calls.append(socket.getdefaulttimeout())
        raise URLError("Name or service not known")

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", offline)
    before = socket.getdefaulttimeout()
    for _ in range(3):
        with pytest.warns(WeightsMissingWarning, match="URLError.*Name or service not known"):
            assert load_weights(lambda state: state, URL, None, "POSEREFINE_TEST_WEIGHTS", True, what="Net",
                                consequence="net off", parameter="net_weights") is None
    assert calls == [weights.DOWNLOAD_TIMEOUT_S]
    assert socket.getdefaulttimeout() == before
