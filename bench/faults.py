"""The fault matrix over MAVLink loopback (see fleet/faults.py for the rows and their bounds).

    python3 bench/faults.py [--rows NAME,NAME] [--speedup max] [--wall-clock] [--json faults.json] [--keep DIR]
    python3 bench/faults.py --in-process [--workers 2] [--json faults.json]

Same as ``mpf-fleet faults``. Over MAVLink each row is a 360 s `paper-dob3` run in lockstep, the
faults simulated inside the SITL on its clock (about 20 s of wall time per row on two cores as
fast as they allow; the whole matrix about 8 minutes); ``--wall-clock`` runs it the old way, on the
wall clock through UDP fault relays at ``--speedup``. In-process (fleet/memfleet.py: the same
nodes, SITL and faults on a simulated network) the whole matrix takes about two minutes.
The table says, per row, the MPF error and path-variable disagreement p95 outside the fault
window, the worst error during it, the recovery time and the verdict.
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run from a checkout

from fleet.cli import main  # noqa: E402  (after the path fix above)

if __name__ == "__main__":
    sys.exit(main(["faults", *sys.argv[1:]]))
