"""The suite's shared pieces: the one tiny run a session makes for the modules that only read a
run, and Hypothesis's profiles. The apps run in this process through tests.cli.run (their
console entry called with the overrides); tests.tiny holds the tiny preset.

Hypothesis draws the same examples on every run (profile ``ci``, the default), so that a failing
draw fails every time, with its example printed; ``HYPOTHESIS_PROFILE=explore`` draws at random.
"""

import os

import pytest
from hypothesis import settings

from tests.bad_inputs import tiny_archive

# pytest-xdist's workers share the cores: torch's own threads would spin-wait on each other's
# (5-40x slower regions, see flockrl/app/machine/threads.py), so each worker takes its share.
if "PYTEST_XDIST_WORKER_COUNT" in os.environ:
    import torch

    torch.set_num_threads(max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))

settings.register_profile("ci", derandomize=True, print_blob=True, deadline=None)
settings.register_profile("explore", derandomize=False, print_blob=True, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """One tiny recorded training run (two rounds of the tiny preset), made once per session for
    the tests that only read a run: its checkpoint, archive.mcap and results. A test that changes
    it copies it first (shutil.copytree into its tmp_path)."""
    return tiny_archive(tmp_path_factory.mktemp("tiny_run")).parent
