import os

import numpy as np
import pytest
import torch

os.environ.setdefault("CTXCTRL_QUIET", "1")
torch.set_num_threads(1)


@pytest.fixture
def rng():
    return np.random.default_rng(0)
