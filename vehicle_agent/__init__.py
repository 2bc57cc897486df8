"""One vehicle of the platoon: its observer step and (as a process) its loop."""
