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


# The suite runs in pytest-xdist workers a file at a time (pyproject: -n 3 --dist loadfile
# --no-loadscope-reorder), handed out in collection order. xdist's own order (files with
# the most tests first) left the few long flights to the end, one worker flying them while
# the others idled. Longest first, so the workers finish together: seconds per file in one
# run of the whole suite at -n 3 (--durations=0), before the cuts noted.
LONGEST_FIRST = (
    "test_tune.py",  # 213 (the soft airframe now on 10 vehicles: about -90)
    "test_fly_networks.py",  # 163 (a grid, not a ring: about -60)
    "test_fly_field.py",  # 102
    "test_fly_serial.py",  # 100
    "test_sitl_flight.py",  # 80
    "test_tui_fast.py",  # 80
    "test_fly.py",  # 78
    "test_fly_field_link.py",  # 75
    "test_fly_regained.py",  # 66
    "test_fly_faults.py",  # 65
    "test_tui_view.py",  # 64
    "test_fly_forward.py",  # 64
    "test_tui_sitl.py",  # 62
    "test_fly_signed.py",  # 59
    "test_sitl_vehicle.py",  # 56
    "test_fly_px4_slow.py",  # 48
    "test_fly_on.py",  # 46
    "test_sitl_px4_mavsdk.py",  # 44
    "test_log_size.py",  # 40
    "test_sitl_px4.py",  # 36
    "test_link_gcs.py",  # 35
    "test_sitl_mavsdk.py",  # 34
    "test_link_signing.py",  # 33
)


def pytest_collection_modifyitems(config, items):
    """The files of LONGEST_FIRST first, in its order; the rest after, as collected."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
