"""Sub-commands of the ``flat-ros`` CLI: each module defines ``NAME``, ``HELP``, ``add_arguments`` and ``run``."""
