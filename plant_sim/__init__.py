"""The platoon plant: true states and noisy position measurements."""
