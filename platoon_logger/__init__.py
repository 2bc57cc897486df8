"""The run's logger: every message of a run into MCAP, and a Rerun recording of it."""
