"""The refinement tests' case: the foam brick in the bundled real frame."""

import pytest

from tests.conftest import FOAM_BRICK


@pytest.fixture(scope="module")
def case(ycbv):
    """``(frame, mesh, instance, visible mask)`` of the foam brick in frame 1 of scene 1."""
    frame = ycbv.load_frame(1, 1)
    inst = next(i for i in ycbv.instances(1, 1) if i.obj_id == FOAM_BRICK)
    return frame, ycbv.mesh(FOAM_BRICK), inst, ycbv.load_mask_visib(inst)
