"""The ``poserefine`` command line (click); each command parses its arguments and calls the library.

Importing it sets OpenMP's wait policy before torch starts: with the default (spinning) policy, torch's idle worker
threads keep spinning, and beside another busy process small torch ops get tens of times slower
(``benchmarks/busy.py``). Passive waiting costs nothing measurable on an idle machine. A value the user has set
(``OMP_WAIT_POLICY=ACTIVE poserefine ...``) is kept.
"""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
