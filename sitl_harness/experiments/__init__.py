"""The paper's experiments: definition files and their cells (``definition``), sweeps over cells
and repetitions on a process pool or Dask with resumable records (``runner``), statistics and
tables (``tables``), figures (``figures``), the paper's own Table 4 for comparison (``paper``) and
``fcs-sitl experiment`` (``cli``).

May import: ``batch``, ``metrics``, ``records``, ``progress`` and ``fcs_companion``.
"""

__all__: list[str] = []
