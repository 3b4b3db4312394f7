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

from hypothesis import settings  # after MAVLINK20, before any pymavlink import

settings.register_profile("ci", derandomize=True, deadline=None)
if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
    settings.load_profile("ci")

