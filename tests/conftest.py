import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from hypothesis import HealthCheck, settings

# The machines are shared and noisy: Hypothesis's own timing checks (a deadline per example, "input
# generation is slow") would fail a test for the load of its neighbours, not for what it tests.
settings.register_profile("shared-machine", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("shared-machine")
