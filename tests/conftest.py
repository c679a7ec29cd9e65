import os
import sys
from pathlib import Path

# Every test's run key, before anything reads the environment: the coordinators, workers and
# recorders a test starts (threads or processes) all hold it (tests/farmkit.py, TEST_RUN_KEY).
os.environ["LEGFARM_RUN_KEY"] = bytes(range(32)).hex()

sys.path.insert(0, str(Path(__file__).parent))

from hypothesis import HealthCheck, settings

# The machines are shared and noisy: Hypothesis's own timing checks (a deadline per example, "input
# generation is slow") would fail a test for the load of its neighbours, not for what it tests.
settings.register_profile("shared-machine", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("shared-machine")


# The suite's wall time is its two test processes' longer share (pytest -n 2). A farm run of 10 to 40
# seconds that starts last leaves the other process idle for as long: those marked "long" go first, so
# that the short tests fill in around them.
def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda item: item.get_closest_marker("long") is None)  # stable: the rest keep order
