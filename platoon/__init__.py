"""Shared core of the platoon observer: model, network, gains, config and simulation.

Everything in this package is pure computation or file formats; the process
loops live in ``vehicle_agent``, ``plant_sim`` and ``platoon_logger``.
"""
