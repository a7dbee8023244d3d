import math

import numpy as np

from poserefine.viz import curves


def test_a_term_of_the_full_size_window_only_is_plotted_with_a_gap(tmp_path, monkeypatch):
    """L_perceptual is compared in the full-size window only: its curve starts where that window does."""
    its = [{"iter": i, "stage": "coarse" if i < 5 else "fine", "total": 2.0 - 0.1 * i, "mask": 1.0 / (i + 1),
            **({"perceptual": 0.5 - 0.01 * i} if i >= 5 else {})} for i in range(10)]
    saved = {}
    monkeypatch.setattr(curves, "save_figure", lambda fig, path, dpi=100: saved.setdefault("fig", fig) and path)
    curves.plot_refine_curves(tmp_path / "c.png", its, best_iter=7)
    lines = {line.get_label(): line.get_ydata() for line in saved["fig"].axes[0].get_lines()}
    assert {"L_self", "mask", "perceptual"} <= set(lines)
    assert np.isnan(lines["perceptual"][:5]).all() and np.allclose(lines["perceptual"][5:], [0.45, 0.44, 0.43, 0.42, 0.41])
    assert not any(math.isnan(v) for v in lines["mask"])


def test_the_curves_are_written(tmp_path):
    its = [{"iter": i, "total": 1.0 / (i + 1), "mask": 0.5 / (i + 1), "rot_err_deg": 10.0 - i, "trans_err_mm": 5.0,
            "add_mm": 3.0} for i in range(6)]
    out = curves.plot_refine_curves(tmp_path / "c.png", its, "title", best_iter=3)
    assert out.exists() and out.stat().st_size > 10_000
