"""pytest configuration shared by the suite.

Hypothesis runs derandomized by default, so a run of the suite (CI's gate)
draws the same examples every time: a property test cannot fail on one
machine and pass on the next.  ``pytest --hypothesis-profile=explore`` draws
fresh random examples (more of them) to look for new counterexamples.
"""
from __future__ import annotations

from hypothesis import settings

settings.register_profile("default", derandomize=True, print_blob=True)
settings.register_profile("explore", derandomize=False, max_examples=1000, print_blob=True)
settings.load_profile("default")
