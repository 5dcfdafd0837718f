"""The fault matrix over MAVLink loopback (see fleet/faults.py for the rows and their bounds).

    python3 bench/faults.py [--rows NAME,NAME] [--speedup 8] [--json faults.json] [--keep DIR]
    python3 bench/faults.py --in-process [--workers 2] [--json faults.json]

Same as ``mpf-fleet faults``. Over MAVLink each row is a 360 s `paper-dob3` run (about a minute of
wall time at 8x on two cores; the whole matrix about 25 minutes); in-process (fleet/memfleet.py:
the same nodes, SITL and faults on a simulated network) the whole matrix takes about two minutes.
The table says, per row, the MPF error and path-variable disagreement p95 outside the fault
window, the worst error during it, the recovery time and the verdict.
"""

import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path = [os.path.dirname(_HERE)] + [p for p in sys.path if os.path.abspath(p or ".") != _HERE]

from fleet.cli import main  # noqa: E402  (after the path fix above)

if __name__ == "__main__":
    sys.exit(main(["faults", *sys.argv[1:]]))
