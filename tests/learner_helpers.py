"""What the training tests share: the skip of the tests that need the optional SBX learner."""

import pytest

from training.learners import sbx_available

#: the tests that need sbx-rl (the [train] extra's optional JAX learner); CI runs without it,
#: its missing-library message is tested there instead (tests/test_learners.py)
needs_sbx = pytest.mark.skipif(not sbx_available(), reason="sbx-rl (JAX) is not installed: the optional learner of "
                               "the [train] extra (pip install 'sbx-rl==0.28.0')")
