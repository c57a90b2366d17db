"""The shipped mission files, experiment definitions and mission JSON Schema.

Installed as the package ``fcs_companion.mission_files`` (package data), so an
installed wheel carries them; :mod:`fcs_companion.shipped` finds them through
``importlib.resources`` and ``fcs-mission examples --out DIR`` copies them out.
"""
