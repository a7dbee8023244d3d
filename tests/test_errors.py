"""InputError: one line naming the input, and intact across processes (worker pools pickle it)."""

import pickle

from poserefine.errors import InputError


def test_input_error_survives_pickling():
    err = pickle.loads(pickle.dumps(InputError("depth.png", "all zeros")))
    assert isinstance(err, InputError)
    assert (err.source, err.problem, str(err)) == ("depth.png", "all zeros", "depth.png: all zeros")
    bare = pickle.loads(pickle.dumps(InputError(None, "no pose")))
    assert (bare.source, str(bare)) == (None, "no pose")
