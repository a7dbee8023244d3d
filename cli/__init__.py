"""The ``poserefine`` command line (click); each command parses its arguments and calls the library.

Importing it sets OpenMP's wait policy to passive before torch starts: with the default (spinning) policy, torch's
idle worker threads keep spinning, and beside another busy process the refinement's many small torch ops slow down
(``benchmarks/busy.py``, docs/results.md). The refinement commands also run on one torch thread
(:func:`.common.refinement_threads`): passive waiting makes two threads slower than spinning ones on an idle machine,
and one thread is as fast as two spinning ones there. Values the user has set
(``OMP_WAIT_POLICY=ACTIVE``, ``OMP_NUM_THREADS=2``) are kept.
"""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
