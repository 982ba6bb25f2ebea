"""ccrig_data: simulated environments, random-interaction collection, LeRobot v3 dataset I/O and storage."""
