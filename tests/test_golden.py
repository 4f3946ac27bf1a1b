"""The same seeds give the same results as the code that made tests/golden/ (see tests/golden.py)."""

import torch

from tests import golden


def test_a_short_training_and_an_evaluation_repeat_the_golden_files(tmp_path):
    want = golden.golden()
    made_on = want.pop("made_on")
    exact = made_on == {"cpu": golden.cpu(), "torch": str(torch.__version__)}
    found = golden.differences(golden.outputs(tmp_path), want, exact=exact)
    assert not found, f"{len(found)} differences from tests/golden/ (made on {made_on}):\n" + "\n".join(found[:20])
