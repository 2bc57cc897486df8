"""The deployment layer: what the processes share to run the core over Zenoh.

``wire`` (key expressions and the message schema), ``transport`` (sessions,
liveliness, counters), ``router``, ``launcher`` (``platoon up``), ``compose``,
``scenario`` (timed failure events), ``process_args``.
"""
