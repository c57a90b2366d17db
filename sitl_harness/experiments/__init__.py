"""The paper's experiments: definition files, sweeps over cells and repetitions (process pool or
Dask), resumable records, tables and figures, and the paper's own Table 4 for comparison.

May import: ``batch``, ``metrics``, ``records``, ``progress`` and ``fcs_companion``.
"""

__all__: list[str] = []
