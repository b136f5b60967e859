"""The fuzz tests' hypothesis profile "fuzz", and ``fuzz_support`` made importable.

``HYPOTHESIS_PROFILE=fuzz`` runs many more examples per reader (minutes, not seconds); the
default ("armtrack", from tests/conftest.py) keeps the suite fast for CI. Both are derandomized,
so a run is repeatable; the mutations are drawn by hypothesis, hence seeded too. Run it with
``HYPOTHESIS_PROFILE=fuzz pytest tests/fuzz`` (tests/conftest.py leaves that profile to us).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from hypothesis import HealthCheck, settings

settings.register_profile(
    "fuzz",
    parent=settings.get_profile("armtrack"),
    max_examples=2000,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
if os.environ.get("HYPOTHESIS_PROFILE") == "fuzz":
    settings.load_profile("fuzz")

sys.path.insert(0, str(Path(__file__).resolve().parent))  # for `import fuzz_support`
