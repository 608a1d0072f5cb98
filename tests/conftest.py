"""Test-suite settings shared by every module."""

import os

from hypothesis import settings

# In CI the property tests draw the same examples every run (a red CI then always reproduces);
# locally they explore new examples each run. `HYPOTHESIS_PROFILE=dev` opts out in CI.
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.register_profile("dev", print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci" if os.environ.get("CI") else "dev"))
