"""Suite-wide settings.

Under CI (CI=true) hypothesis runs derandomized: the same examples every run, so a
submission's result does not depend on the draw. Locally it explores new examples each
run, which is how the fuzz tests find new bugs (found ones are kept in .hypothesis/).
"""

import os

# pymavlink's mavutil picks its dialect, MAVLink 1 or 2, once, when it is first imported,
# from MAVLINK20; a connection made as MAVLink 1 switches to 2 at the first MAVLink 2 frame
# it receives by making a new encoder, which drops a signing key set up before (a test's
# signed ground station then sent unsigned frames, refused by the vehicle: two suite runs
# failed so, the order of imports deciding). Every test speaks MAVLink 2 from the start.
os.environ.setdefault("MAVLINK20", "1")
# One BLAS thread in every test process and the simulators and ground stations they start
# (the environment is inherited; OpenBLAS reads it once, when numpy is first imported):
# every matrix here is small, and a second thread mostly spins on the core the other
# worker's flights need. `swarmgcs tune` of the paper's flight took 52.5 s of CPU in 27.1 s
# of wall time with OpenBLAS's own threads, 31.6 s in 31.7 s with one
# (`python3 bench/suite_costs.py tune`, this machine, alone).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from hypothesis import settings  # after MAVLINK20, before any pymavlink import

settings.register_profile("ci", derandomize=True, deadline=None)
if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
    settings.load_profile("ci")

