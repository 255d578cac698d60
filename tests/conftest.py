"""Test-wide settings: headless plotting and one torch thread.

The tests use small tensors, for which intra-op threading costs more than it gains (and on a
loaded 2-core machine oversubscription makes it far slower).
"""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import torch  # noqa: E402

torch.set_num_threads(1)
