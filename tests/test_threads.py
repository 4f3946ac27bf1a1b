"""The thread policy: a fixed count when asked, else the cores the rest of the machine left idle."""

import subprocess
import sys
import time

import pytest
import torch
from tensordict import TensorDict

from flockrl.app.machine import threads
from flockrl.errors import BadInput
from flockrl.keys import ACTION, EXPERT_ACTION, HISTORY
from flockrl.learn.imitation import ImitationLearner
from flockrl.learn.policy import AggregationGNN


@pytest.fixture(autouse=True)
def restore_threads(monkeypatch):
    before = torch.get_num_threads()
    monkeypatch.setattr(threads, "_policy", None)
    monkeypatch.setenv(threads.DYNAMIC_THREADS, "0")  # keep this process's compiled kernels as they are
    yield
    torch.set_num_threads(before)


def policy_seeing(others: float) -> threads.ThreadPolicy:
    policy = threads.ThreadPolicy(None)
    policy.load.update = lambda: others
    return policy


def test_a_fixed_count_and_bad_counts():
    assert threads.configure(1) == 1 == torch.get_num_threads()
    assert "threads=1" in threads.describe()
    for bad in (0, 2.5, "2", True):
        with pytest.raises(BadInput, match="threads="):
            threads.configure(bad)


def test_the_default_takes_the_idle_cores(monkeypatch):
    monkeypatch.setattr(threads, "cores", lambda: 4)
    assert policy_seeing(0.0).threads() == 4
    assert policy_seeing(1.0).threads() == 3  # one busy process elsewhere
    assert policy_seeing(1.6).threads() == 2
    assert policy_seeing(7.0).threads() == 1  # never none


def test_before_configure_nothing_changes():
    torch.set_num_threads(1)
    assert threads.apply() == 1 and "not configured" in threads.describe()


def test_the_load_monitor_sees_other_processes_not_this_one():
    monitor = threads.LoadMonitor()
    monitor.update()  # the first look
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(threads.SAMPLE_S + 0.3)
        seen_busy = monitor.update()
    finally:
        busy.kill()
        busy.wait()
    spin_until = time.monotonic() + threads.SAMPLE_S + 0.3
    while time.monotonic() < spin_until:  # this process's own work is not load
        pass
    seen_self = monitor.update()
    assert seen_busy > 0.3  # a busy process has one core (or most of it, beside other jobs)
    assert seen_self < seen_busy


def test_updates_follow_the_load(monkeypatch):
    policy = AggregationGNN(K=3)
    learner = ImitationLearner(policy, label_key=EXPERT_ACTION, action_key=ACTION, capacity=50, hook=threads.apply)
    learner.add(TensorDict({HISTORY: torch.randn(50, 4, 3, 6), EXPERT_ACTION: torch.randn(50, 4, 2)}, [50]))
    monkeypatch.setattr(threads, "cores", lambda: 2)
    for others, expected in ((1.0, 1), (0.0, 2)):
        monkeypatch.setattr(threads, "_policy", policy_seeing(others))
        learner.update(30)
        assert torch.get_num_threads() == expected  # left so for the next collection
