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



# The suite runs in two pytest-xdist workers a file at a time (pyproject: --dist loadfile
# --no-loadscope-reorder), handed out in collection order. xdist's own order (files with
# the most tests first) leaves the files of one or two long flights to the end (the
# 57600-baud serial flight, 95 s, was among the last), one worker flying them while the
# other idles. The long files first, so the two workers finish together; the 260-vehicle
# flight (both cores) first of all, so it never flies beside the CPU-bound tune fits.
# Seconds per file in one run of the whole suite at -n 2 (--durations=0).
LONGEST_FIRST = (
    "test_fly_networks.py",
    "test_fly_serial.py",
    "test_tune.py",
    "test_fly_field.py",
    "test_sitl_flight.py",
    "test_tui_fast.py",
    "test_fly.py",
    "test_fly_field_link.py",
    "test_fly_regained.py",
    "test_fly_faults.py",
    "test_fly_disarmed.py",
    "test_tui_view.py",
    "test_fly_forward.py",
    "test_tui_sitl.py",
    "test_fly_signed.py",
    "test_sitl_vehicle.py",
    "test_fly_px4_slow.py",
    "test_fly_on.py",
    "test_sitl_px4_mavsdk.py",
    "test_log_size.py",
    "test_sitl_px4.py",
    "test_link_gcs.py",
    "test_sitl_mavsdk.py",
    "test_link_signing.py",
)


def pytest_collection_modifyitems(config, items):
    """The files of LONGEST_FIRST first, in its order; the rest after, as collected."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
