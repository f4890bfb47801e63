"""ModeWatch core library: physics, messages, keys, features and model, with no I/O loops."""

import os

# The compiled kernels run on numba's OpenMP pool. Its idle threads spin by default,
# taking the cores the next step of a pipeline (or the next process on a 2-core
# instrument PC) needs: measured here, emulator -> featurizer over Zenoh ran 4x slower.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
