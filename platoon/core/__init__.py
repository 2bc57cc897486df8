"""The numerical core: pure computation and file formats, no Zenoh and nothing of the processes.

``model`` (one vehicle), ``graph`` (the network and its failure scenarios),
``config`` (loading and validation), ``observer`` (the step every vehicle
runs), ``plant`` (the true platoon), ``estimation`` (error dynamics, the
centralized filter, the information limit), ``ccl`` and ``h2`` (gain design),
``gainbook``, ``survivable``, ``simulation``, ``plots``, ``threads``.
"""
