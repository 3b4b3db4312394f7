"""Suite-wide settings.

Under CI (CI=true) hypothesis runs derandomized: the same examples every run, so a
submission's result does not depend on the draw. Locally it explores new examples each
run, which is how the fuzz tests find new bugs (found ones are kept in .hypothesis/).
"""

import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, deadline=None)
if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
    settings.load_profile("ci")
