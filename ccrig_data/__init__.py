"""ccrig_data: simulated environments, random-interaction collection, LeRobot v3 dataset I/O and storage."""

import os
import warnings

# lerobot re-enables `datasets` progress bars after each load; the env var keeps them off for good
# (ccrig shows its own progress bars).
os.environ.setdefault("HF_DATASETS_DISABLE_PROGRESS_BARS", "1")
warnings.filterwarnings("ignore", message="Cannot enable progress bars")
