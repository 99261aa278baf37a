"""The test processes compile with the commands' XLA settings (``devices.use_cpu_cores``, which
every command calls first), so a run started by a command and resumed here, or compared with
one here, rounds the same way."""

import os
import tempfile
from collections import Counter

from dcjax import devices

devices.use_cpu_cores(1)
# The commands' shared compile cache (experiments.reproduce.shared_compile_cache) goes to a
# folder of this test session, not the user's, also for the commands run as subprocesses.
os.environ.setdefault("DCJAX_COMPILE_CACHE", tempfile.mkdtemp(prefix="dcjax-test-cache-"))

# The longest file first: test_reproduce.py's fixture runs the whole pipeline twice (4-7
# minutes, most of the suite's critical path), so it should start at once, beside the rest.
# xdist hands out files in this order (``--no-loadscope-reorder``); its own order, by number
# of tests, handed it out fifth. Measured on one slow day: 707 s then, 668 s and 694 s this
# way, a gain within the machine's drift.
FIRST = "tests/test_reproduce.py"


def _file(item) -> str:
    return item.nodeid.split("::")[0]


def pytest_collection_modifyitems(config, items):
    """FIRST, then the other files by number of tests (xdist's own order); a file's tests
    stay together and in order."""
    per_file = Counter(_file(item) for item in items)
    items.sort(key=lambda item: (_file(item) != FIRST, -per_file[_file(item)]))
